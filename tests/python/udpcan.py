"""A python-can bus for modarm's virtual CAN bus (DESIGN.md §2.3, docs/protocol.md §3): one classic frame per UDP datagram.

Datagram: can_id as u32 big-endian with SocketCAN's flag bits (31 extended,
30 remote request, 29 error frame), one byte DLC, then DLC data bytes. The
bus is a multicast group on loopback (interface 127.0.0.1, TTL 0, loopback
on); every node binds the group's port, so the port is shared. Every node
receives every frame, its own included, as on a real bus: this adapter
passes its own frames up too, as a real CAN controller's receive path does
not, so python-can's `receive_own_messages` is honoured by dropping frames
this bus sent itself.

This adapter is ours; what runs over it (the canopen library's SDO client)
is not.
"""

import select
import socket
import struct
import time

import can

EFF_FLAG = 0x8000_0000
RTR_FLAG = 0x4000_0000
ERR_FLAG = 0x2000_0000
EFF_MASK = 0x1FFF_FFFF
SFF_MASK = 0x7FF
SO_TIMESTAMPNS = getattr(socket, "SO_TIMESTAMPNS", 35)


def encode(msg):
    """The datagram of one python-can message."""
    if msg.is_fd:
        raise can.CanOperationError("the virtual bus carries classic CAN frames only")
    can_id = msg.arbitration_id & (EFF_MASK if msg.is_extended_id else SFF_MASK)
    if msg.is_extended_id:
        can_id |= EFF_FLAG
    if msg.is_remote_frame:
        can_id |= RTR_FLAG
    if msg.is_error_frame:
        can_id |= ERR_FLAG
    data = b"" if msg.is_remote_frame else bytes(msg.data)
    if len(data) > 8 or msg.dlc > 8:
        raise can.CanOperationError(f"a classic frame carries at most 8 bytes, not {max(len(data), msg.dlc)}")
    dlc = msg.dlc if msg.is_remote_frame else len(data)
    return struct.pack(">IB", can_id, dlc) + data


def decode(datagram, timestamp):
    """The python-can message of one datagram, or None when it is malformed."""
    if len(datagram) < 5:
        return None
    can_id, dlc = struct.unpack(">IB", datagram[:5])
    rtr = bool(can_id & RTR_FLAG)
    if dlc > 8 or (not rtr and len(datagram) != 5 + dlc):
        return None
    ext = bool(can_id & EFF_FLAG)
    return can.Message(
        timestamp=timestamp,
        arbitration_id=can_id & (EFF_MASK if ext else SFF_MASK),
        is_extended_id=ext,
        is_remote_frame=rtr,
        is_error_frame=bool(can_id & ERR_FLAG),
        dlc=dlc,
        data=b"" if rtr else datagram[5:],
    )


class UdpCanBus(can.BusABC):
    """python-can bus on modarm's virtual CAN bus, channel `udp://GROUP:PORT`."""

    def __init__(self, channel, can_filters=None, receive_own_messages=False, **kwargs):
        spec = str(channel)
        if not spec.startswith("udp://"):
            raise can.CanInitializationError(f"channel {spec!r}: expected udp://GROUP:PORT")
        group, port = spec[len("udp://") :].rsplit(":", 1)
        self._dest = (group, int(port))
        self._own = receive_own_messages
        s = socket.socket(socket.AF_INET, socket.SOCK_DGRAM, socket.IPPROTO_UDP)
        s.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)
        s.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEPORT, 1)
        # The cycle puts about 7000 frames a second on the bus; room for a stall of this process.
        s.setsockopt(socket.SOL_SOCKET, socket.SO_RCVBUF, 4 << 20)
        # Each message's timestamp is the kernel's arrival time (CLOCK_REALTIME,
        # as time.time()), not when this process got round to reading it.
        s.setsockopt(socket.SOL_SOCKET, SO_TIMESTAMPNS, 1)
        s.bind(self._dest)
        lo = socket.inet_aton("127.0.0.1")
        s.setsockopt(socket.IPPROTO_IP, socket.IP_ADD_MEMBERSHIP, socket.inet_aton(group) + lo)
        s.setsockopt(socket.IPPROTO_IP, socket.IP_MULTICAST_IF, lo)
        s.setsockopt(socket.IPPROTO_IP, socket.IP_MULTICAST_TTL, 0)
        s.setsockopt(socket.IPPROTO_IP, socket.IP_MULTICAST_LOOP, 1)
        self._sock = s
        # What this bus sent and has not yet seen come back, to tell its own frames apart.
        self._sent = []
        self.malformed = 0
        self.channel_info = f"modarm virtual CAN bus {spec}"
        super().__init__(channel=spec, can_filters=can_filters, **kwargs)

    def send(self, msg, timeout=None):
        datagram = encode(msg)
        self._sock.sendto(datagram, self._dest)
        if not self._own:
            self._sent.append(datagram)
            del self._sent[:-64]

    def _recv_internal(self, timeout):
        deadline = None if timeout is None else time.monotonic() + timeout
        while True:
            left = None if deadline is None else max(0.0, deadline - time.monotonic())
            ready, _, _ = select.select([self._sock], [], [], left)
            if not ready:
                return None, False
            datagram, ancillary, _, _ = self._sock.recvmsg(64, socket.CMSG_SPACE(16))
            if datagram in self._sent:
                self._sent.remove(datagram)
                continue
            stamp = time.time()
            for level, kind, data in ancillary:
                if level == socket.SOL_SOCKET and kind == SO_TIMESTAMPNS and len(data) >= 16:
                    sec, nsec = struct.unpack("qq", data[:16])
                    stamp = sec + nsec * 1e-9
            msg = decode(datagram, stamp)
            if msg is None:
                self.malformed += 1
                continue
            return msg, False

    def shutdown(self):
        super().shutdown()
        self._sock.close()
