"""A serial line for the DAQ link without hardware: a pseudo-terminal pair bridged to UDP.

    python -m protocol.ptybridge --udp 127.0.0.1:4560
    /dev/pts/7                      <- printed on stdout: give it to onboard --daq serial:/dev/pts/7

Bytes the onboard process writes to the pty's slave end leave as UDP datagrams to
the sitl's DAQ port; datagrams coming back are written to the pty. The onboard side
is a real tty (termios raw mode, a byte stream that may split MAVLink frames
anywhere), exactly what it sees on a real UART; only the sitl end is UDP.
"""

from __future__ import annotations

import argparse
import os
import selectors
import signal
import socket
import sys
import tty


def bridge(udp: tuple[str, int], ready=print) -> None:
    master, slave = os.openpty()
    tty.setraw(master)
    path = os.ttyname(slave)
    sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    sock.bind(("127.0.0.1", 0))
    sock.setblocking(False)
    os.set_blocking(master, False)
    sel = selectors.DefaultSelector()
    sel.register(master, selectors.EVENT_READ, "pty")
    sel.register(sock, selectors.EVENT_READ, "udp")
    stop = []
    signal.signal(signal.SIGTERM, lambda *a: stop.append(1))
    signal.signal(signal.SIGINT, lambda *a: stop.append(1))
    ready(path)
    # keep the slave open too, so the pty survives the onboard process reopening it
    while not stop:
        for key, _ in sel.select(0.2):
            try:
                if key.data == "pty":
                    data = os.read(master, 65536)
                    if data:
                        sock.sendto(data, udp)
                else:
                    data, _ = sock.recvfrom(65536)
                    view = memoryview(data)
                    while view:
                        view = view[os.write(master, view):]
            except (BlockingIOError, InterruptedError):
                continue
            except OSError:
                continue  # the far end is gone for a moment: drop, as a UART would
    os.close(slave)
    os.close(master)
    sock.close()


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(prog="ptybridge", description=__doc__.split("\n\n")[0])
    ap.add_argument("--udp", required=True, help="HOST:PORT of the sitl's DAQ port")
    a = ap.parse_args(argv)
    host, _, port = a.udp.rpartition(":")
    bridge((host, int(port)), ready=lambda p: (print(p), sys.stdout.flush()))
    return 0


if __name__ == "__main__":
    sys.exit(main())
