"""A python-can bus over a socket that carries Linux's `struct can_frame`, 16 bytes a frame: a CAN_RAW socket
speaks it on the line, and either end of a socket pair speaks it between two processes, as the twin's drives
answer the cell from their own process (this machine's kernel may have no vcan)."""

from __future__ import annotations

import errno
import select
import socket
import struct
import time

import can

CAN_FRAME = struct.Struct("=IB3x8s")  # can_id (with the EFF/RTR/ERR flags), dlc, padding, data
CAN_EFF_FLAG, CAN_RTR_FLAG, CAN_ERR_FLAG = 0x80000000, 0x40000000, 0x20000000
SO_TIMESTAMPNS = getattr(socket, "SO_TIMESTAMPNS", 35)  # Linux's value; Python names it from 3.13 on some builds
TIMESPEC = struct.Struct("=qq")


def pack(msg: can.Message) -> bytes:
    can_id = msg.arbitration_id
    if msg.is_extended_id:
        can_id |= CAN_EFF_FLAG
    if msg.is_remote_frame:
        can_id |= CAN_RTR_FLAG
    if msg.is_error_frame:
        can_id |= CAN_ERR_FLAG
    return CAN_FRAME.pack(can_id, msg.dlc, bytes(msg.data).ljust(8, b"\0"))


def unpack(data: bytes, timestamp: float) -> can.Message:
    can_id, dlc, payload = CAN_FRAME.unpack(data)
    extended = bool(can_id & CAN_EFF_FLAG)
    return can.Message(timestamp=timestamp, arbitration_id=can_id & (0x1FFFFFFF if extended else 0x7FF),
                       is_extended_id=extended, is_remote_frame=bool(can_id & CAN_RTR_FLAG),
                       is_error_frame=bool(can_id & CAN_ERR_FLAG), dlc=dlc, data=payload[:dlc])


class FdBus(can.BusABC):
    """Frames over a connected datagram or seqpacket socket (one frame per datagram). With `kernel_stamps`,
    a received frame's timestamp is the kernel's (SO_TIMESTAMPNS, wall clock): when it arrived, not when this
    process got round to reading it."""

    def __init__(self, sock: socket.socket, channel: str = "fd", kernel_stamps: bool = False, **kwargs) -> None:
        self.sock = sock
        self.sock.setblocking(False)
        self.kernel_stamps = kernel_stamps
        if kernel_stamps:
            sock.setsockopt(socket.SOL_SOCKET, SO_TIMESTAMPNS, 1)
        self.channel_info = f"struct can_frame over fd {sock.fileno()} ({channel})"
        super().__init__(channel=channel, **kwargs)

    def send(self, msg: can.Message, timeout: float | None = None) -> None:
        try:
            self.sock.send(pack(msg))
        except BlockingIOError:
            if not select.select([], [self.sock], [], timeout or 0.0)[1]:
                raise can.CanOperationError("send buffer full", errno.EAGAIN) from None
            self.sock.send(pack(msg))
        except OSError as e:
            raise can.CanOperationError(f"the wire is gone: {e}") from None

    def _read(self) -> tuple[bytes, float]:
        if not self.kernel_stamps:
            return self.sock.recv(CAN_FRAME.size), time.time()
        data, ancillary, _, _ = self.sock.recvmsg(CAN_FRAME.size, 64)
        for level, kind, value in ancillary:
            if level == socket.SOL_SOCKET and kind == SO_TIMESTAMPNS:
                sec, nsec = TIMESPEC.unpack_from(value)
                return data, sec + nsec * 1e-9
        return data, time.time()

    def _recv_internal(self, timeout: float | None) -> tuple[can.Message | None, bool]:
        while True:
            try:
                data, stamp = self._read()
            except BlockingIOError:
                if timeout == 0.0 or not select.select([self.sock], [], [], timeout)[0]:
                    return None, False
                try:
                    data, stamp = self._read()
                except BlockingIOError:
                    return None, False
            except OSError:
                return None, False
            if not data:  # the other end closed
                return None, False
            if len(data) == CAN_FRAME.size:  # anything else is no classic CAN frame: nothing of it is read
                return unpack(data, stamp), False

    def shutdown(self) -> None:
        super().shutdown()
        self.sock.close()


def pair() -> tuple[socket.socket, socket.socket]:
    """Two connected ends, one frame per packet, order kept."""
    return socket.socketpair(socket.AF_UNIX, socket.SOCK_SEQPACKET)

