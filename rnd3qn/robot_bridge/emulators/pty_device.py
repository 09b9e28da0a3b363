"""A serial device emulated on a Linux pseudo-terminal, run by a background thread.

The host opens :attr:`PtyDevice.port`, a stable path like ``/dev/ttyACM0`` or
``/dev/serial/by-id/...``: a symlink, in a temporary directory the emulator owns, to the current
pty slave (``/dev/pts/N``); the emulator reads and writes the master side. The USB cable:

- :meth:`PtyDevice.disconnect` pulls it: the symlink disappears and the pty is closed, so the
  host's reads and writes fail (EIO) and reopening the path fails, while the device thread goes
  on (an OpenCR on its battery keeps its firmware cycle, wheels and watchdog running); what it
  sends meanwhile is lost.
- :meth:`PtyDevice.reconnect` plugs it back in: a fresh pty, the symlink pointing at it, the
  device's state untouched. The host must reopen :attr:`~PtyDevice.port`.
- :meth:`PtyDevice.unplug` removes the device for good (the end of a test, or a device that
  vanishes and never comes back): it stops the thread, pulls the cable and deletes the directory.
"""

from __future__ import annotations

import contextlib
import fcntl
import os
import select
import shutil
import tempfile
import threading
import tty
import weakref


class PtyDevice:
    """Base class: owns the pty, its symlink and the thread; subclasses implement :meth:`_run`."""

    def __init__(self, name: str) -> None:
        self.name = name
        self._dir = tempfile.mkdtemp(prefix="rnd3qn-pty-")
        # Removes the directory even if a test never calls unplug.
        self._remove_dir = weakref.finalize(self, shutil.rmtree, self._dir, ignore_errors=True)
        self.port = os.path.join(self._dir, name)
        """Stable path the host opens: a symlink to the current pty, absent while disconnected."""
        self.tty: str | None = None
        """The current pty slave (``/dev/pts/N``), None while disconnected."""
        # Guards the pty fds: the device thread uses them, disconnect/reconnect replace them.
        self._link = threading.Lock()
        self._master: int | None = None
        self._slave: int | None = None
        self._stop = threading.Event()
        self._thread: threading.Thread | None = None
        self._unplugged = False
        self.bytes_in = 0
        """Bytes received from the host."""
        self.bytes_out = 0
        """Bytes delivered to the host."""
        self.bytes_lost = 0
        """Bytes the host did not take in time (pty buffer full) or sent while disconnected,
        dropped like a real device."""
        self.reconnect()

    @property
    def plugged(self) -> bool:
        """True while the cable is in: False after :meth:`disconnect` or :meth:`unplug`."""
        return self._master is not None

    def start(self) -> PtyDevice:
        """Start the device thread (returns self)."""
        if self._unplugged:
            raise RuntimeError(f"{self.name} was unplugged; create a new emulator")
        if self._thread is None:
            self._thread = threading.Thread(target=self._main, name=self.name, daemon=True)
            self._thread.start()
        return self

    def disconnect(self) -> None:
        """Pull the USB cable: the symlink goes, the pty closes, the device keeps running
        (idempotent)."""
        with self._link:
            with contextlib.suppress(FileNotFoundError):
                os.unlink(self.port)
            for fd in (self._master, self._slave):
                if fd is not None:
                    with contextlib.suppress(OSError):
                        os.close(fd)
            self._master = self._slave = None
            self.tty = None

    def reconnect(self) -> None:
        """Plug the cable back in: a fresh pty behind :attr:`port` (idempotent while plugged)."""
        with self._link:
            if self._unplugged:
                raise RuntimeError(f"{self.name} was unplugged; create a new emulator")
            if self._master is not None:
                return
            master, slave = os.openpty()
            try:
                # Raw mode: no echo, no newline translation, no signal characters on the device
                # side. The device keeps the slave open too, so the master never reads EIO
                # while the host has it closed (between its reopen attempts).
                tty.setraw(slave)
                flags = fcntl.fcntl(master, fcntl.F_GETFL)
                fcntl.fcntl(master, fcntl.F_SETFL, flags | os.O_NONBLOCK)
                name = os.ttyname(slave)
                os.symlink(name, self.port)
            except BaseException:
                os.close(master)
                os.close(slave)
                raise
            self.tty, self._master, self._slave = name, master, slave

    def unplug(self) -> None:
        """Remove the device for good: stop its thread, pull the cable, delete the symlink's
        directory (idempotent)."""
        self._unplugged = True
        self._stop.set()
        if self._thread is not None and self._thread is not threading.current_thread():
            self._thread.join(timeout=5.0)
        self.disconnect()
        self._remove_dir()

    def __enter__(self) -> PtyDevice:
        return self.start()

    def __exit__(self, *exc: object) -> None:
        self.unplug()

    def _main(self) -> None:
        try:
            self._run()
        finally:
            self.disconnect()  # a device whose thread ended is gone from the bus

    def _run(self) -> None:
        raise NotImplementedError

    def _receive(self, timeout: float) -> bytes:
        """Bytes from the host, waiting at most `timeout` s (b"" if none or disconnected)."""
        timeout = max(0.0, timeout)
        with self._link:
            master = self._master
            if master is not None:
                ready, _, _ = select.select([master], [], [], timeout)
                if not ready:
                    return b""
                try:
                    data = os.read(master, 4096)
                except (BlockingIOError, InterruptedError):
                    return b""
                self.bytes_in += len(data)
                return data
        self._stop.wait(timeout)  # cable out: nothing arrives, the device goes on
        return b""

    def _send(self, data: bytes) -> None:
        """Write to the host; what does not fit in the pty buffer, or finds the cable out, is
        lost."""
        view = memoryview(data)
        with self._link:
            while view and self._master is not None:
                try:
                    n = os.write(self._master, view)
                except BlockingIOError:
                    break
                self.bytes_out += n
                view = view[n:]
        self.bytes_lost += len(view)
