"""A serial device emulated on a Linux pseudo-terminal, run by a background thread.

The host opens :attr:`PtyDevice.port` (``/dev/pts/N``) exactly like a USB serial device; the
emulator reads and writes the master side. :meth:`PtyDevice.unplug` closes both ends, which the
host sees as a vanished device (reads and writes fail with EIO), like pulling the USB cable.
"""

from __future__ import annotations

import contextlib
import fcntl
import os
import select
import threading
import tty


class PtyDevice:
    """Base class: owns the pty and the thread; subclasses implement :meth:`_run`."""

    def __init__(self, name: str) -> None:
        self._master, self._slave = os.openpty()
        # Raw mode: no echo, no newline translation, no signal characters on the device side.
        tty.setraw(self._slave)
        flags = fcntl.fcntl(self._master, fcntl.F_GETFL)
        fcntl.fcntl(self._master, fcntl.F_SETFL, flags | os.O_NONBLOCK)
        self.port = os.ttyname(self._slave)
        """Path of the device the host opens."""
        self.name = name
        self._stop = threading.Event()
        self._thread: threading.Thread | None = None
        self._closed = False
        self.bytes_in = 0
        """Bytes received from the host."""
        self.bytes_out = 0
        """Bytes delivered to the host."""
        self.bytes_lost = 0
        """Bytes the host did not take in time (pty buffer full), dropped like a real device."""

    @property
    def plugged(self) -> bool:
        """False once :meth:`unplug` has run."""
        return not self._closed

    def start(self) -> PtyDevice:
        """Start the device thread (returns self)."""
        if self._closed:
            raise RuntimeError(f"{self.name} was unplugged; create a new emulator")
        if self._thread is None:
            self._thread = threading.Thread(target=self._main, name=self.name, daemon=True)
            self._thread.start()
        return self

    def unplug(self) -> None:
        """Stop the device and close the pty (idempotent)."""
        self._stop.set()
        if self._thread is not None and self._thread is not threading.current_thread():
            self._thread.join(timeout=5.0)
        self._close_fds()

    def __enter__(self) -> PtyDevice:
        return self.start()

    def __exit__(self, *exc: object) -> None:
        self.unplug()

    def _close_fds(self) -> None:
        if not self._closed:
            self._closed = True
            for fd in (self._master, self._slave):
                with contextlib.suppress(OSError):
                    os.close(fd)

    def _main(self) -> None:
        try:
            self._run()
        finally:
            self._close_fds()

    def _run(self) -> None:
        raise NotImplementedError

    def _receive(self, timeout: float) -> bytes:
        """Bytes from the host, waiting at most `timeout` s (b"" if none)."""
        ready, _, _ = select.select([self._master], [], [], max(0.0, timeout))
        if not ready:
            return b""
        try:
            data = os.read(self._master, 4096)
        except (BlockingIOError, InterruptedError):
            return b""
        self.bytes_in += len(data)
        return data

    def _send(self, data: bytes) -> None:
        """Write to the host; what does not fit in the pty buffer is lost."""
        view = memoryview(data)
        while view:
            try:
                n = os.write(self._master, view)
            except BlockingIOError:
                self.bytes_lost += len(view)
                return
            self.bytes_out += n
            view = view[n:]
