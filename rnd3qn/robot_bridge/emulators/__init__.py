"""Serial device emulators on pseudo-terminals: the OpenCR board and the LDS-01 / LDS-02 lidars."""
