"""drive-sim's object dictionaries (DESIGN.md §2.3, docs/protocol.md §3) read by the canopen library's SDO client, which this project did not write.

The SDO client runs on python-can over our own adapter for the virtual bus
(udpcan.py). tests/field_independent.rs starts drive-sim and motion-ctrl and
runs it:

    python sdo_contract.py --can udp://239.255.74.1:47000 --sim http://127.0.0.1:7300 \\
        --expect swing:110,swing:110,swing:90,rotary:70,swing:70,rotary:70

`--expect` lists each joint's module kind and size, node 1 first. Exit status
0 when every check holds; otherwise the first failed check is printed.
"""

import argparse
import json
import math
import sys
import urllib.request

import canopen
from canopen.sdo import SdoAbortedError

from udpcan import UdpCanBus

VENDOR_ID = 0x004D_4152  # "MAR"
DEVICE_TYPE = 0x0002_0192  # CiA 402 drive profile, servo
KIND_CODES = {"rotary": 0, "swing": 1, "prismatic": 2}  # 0x2000 sub 1
COUNTS_PER_REV = 1 << 19

ABORT_NO_OBJECT = 0x0602_0000
ABORT_NO_SUB_INDEX = 0x0609_0011
ABORT_READ_ONLY = 0x0601_0002
ABORT_VALUE_RANGE = 0x0609_0030


class ContractError(Exception):
    """A check of the contract failed."""


def check(cond, what):
    if not cond:
        raise ContractError(what)


def u(data, signed=False):
    return int.from_bytes(data, "little", signed=signed)


def abort_of(call, code, what):
    try:
        got = call()
    except SdoAbortedError as e:
        check(e.code == code, f"{what}: expected abort {code:#010x}, got {e.code:#010x}")
        return
    raise ContractError(f"{what}: expected abort {code:#010x}, the transfer succeeded with {got!r}")


def plant_state(sim):
    with urllib.request.urlopen(f"{sim}/api/state", timeout=5) as r:
        return json.load(r)


def run(can_spec, sim, expect):
    bus = UdpCanBus(can_spec)
    network = canopen.Network(bus)
    network.connect()
    try:
        check_nodes(network, sim, expect)
    finally:
        network.disconnect()


def check_nodes(network, sim, expect):
    nodes = []
    for i, _ in enumerate(expect):
        node = canopen.RemoteNode(i + 1, canopen.ObjectDictionary())
        # The bus carries the control cycle too and this is a Python process
        # on a shared machine: give each answer time, and retry a lost one.
        node.sdo.RESPONSE_TIMEOUT = 2.0
        node.sdo.MAX_RETRIES = 3
        network.add_node(node)
        nodes.append(node)
    for node, (kind, size) in zip(nodes, expect):
        n = node.id
        sdo = node.sdo
        # CiA 301: device type and the identity object 0x1018, expedited uploads.
        check(u(sdo.upload(0x1000, 0)) == DEVICE_TYPE, f"node {n} 0x1000 device type")
        check(u(sdo.upload(0x1018, 0)) == 4, f"node {n} 0x1018 has 4 sub-indices")
        vendor = u(sdo.upload(0x1018, 1))
        product = u(sdo.upload(0x1018, 2))
        revision = u(sdo.upload(0x1018, 3))
        serial = u(sdo.upload(0x1018, 4))
        check(vendor == VENDOR_ID, f"node {n} vendor {vendor:#x}")
        check(product == size, f"node {n} product code {product}, expected the module size {size}")
        check(revision >= 1, f"node {n} revision {revision}")
        # The module identity (manufacturer area 0x2000): kind, size, serial.
        check(u(sdo.upload(0x2000, 0)) >= 3, f"node {n} 0x2000 sub-index count")
        got_kind = u(sdo.upload(0x2000, 1))
        check(got_kind == KIND_CODES[kind], f"node {n} module kind {got_kind}, expected {kind} ({KIND_CODES[kind]})")
        check(u(sdo.upload(0x2000, 2)) == size, f"node {n} module size")
        check(u(sdo.upload(0x2000, 3)) == serial, f"node {n} module serial differs from 0x1018 sub 4 ({serial:#x})")
        # The device name 0x1008 is longer than 4 bytes: a segmented upload.
        name = sdo.upload(0x1008, 0).decode("ascii")
        check(len(name) > 4, f"node {n} device name {name!r} should need a segmented transfer")
        check(str(size) in name and kind in name, f"node {n} device name {name!r} names the module")
        # The same object read as a stream through the segmented protocol, forced.
        with sdo.open(0x1008, 0, mode="rb", force_segment=True) as f:
            check(f.read().decode("ascii") == name, f"node {n} forced segmented upload of 0x1008")
        # Position actual 0x6064 agrees with the plant.
        counts = u(sdo.upload(0x6064, 0), signed=True)
        q = plant_state(sim)["joints"][n - 1]["q"]
        want = round(q / (2 * math.pi) * COUNTS_PER_REV)
        check(abs(counts - want) <= 2, f"node {n} 0x6064 = {counts} counts but the plant is at {q} rad ({want})")
        # Aborts: no object, no sub-index, read only, value range; each changes nothing.
        abort_of(lambda: sdo.upload(0x1234, 0), ABORT_NO_OBJECT, f"node {n} upload of 0x1234")
        abort_of(lambda: sdo.upload(0x1018, 9), ABORT_NO_SUB_INDEX, f"node {n} upload of 0x1018 sub 9")
        abort_of(lambda: sdo.download(0x6041, 0, b"\x00\x00"), ABORT_READ_ONLY, f"node {n} download to 0x6041")
        abort_of(lambda: sdo.download(0x6060, 0, b"\x03"), ABORT_VALUE_RANGE, f"node {n} download of mode 3")
        check(sdo.upload(0x6060, 0) == b"\x08", f"node {n} 0x6060 still cyclic synchronous position")
        # A write that is allowed, as a segmented download, and read back.
        hb = sdo.upload(0x1017, 0)
        sdo.download(0x1017, 0, hb, force_segment=True)
        check(sdo.upload(0x1017, 0) == hb, f"node {n} 0x1017 after a segmented download")
        print(f"node {n}: {name!r}, vendor {vendor:#x}, product {product}, serial {serial:#x}, 0x6064 {counts}")


def parse_expect(text):
    out = []
    for item in text.split(","):
        kind, size = item.split(":")
        if kind not in KIND_CODES:
            raise SystemExit(f"--expect: unknown module kind {kind!r}; use one of {sorted(KIND_CODES)}")
        out.append((kind, int(size)))
    return out


def main():
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--can", required=True, help="the virtual bus, udp://GROUP:PORT")
    p.add_argument("--sim", required=True, help="drive-sim's control API, http://host:port")
    p.add_argument("--expect", required=True, help="kind:size per joint, node 1 first")
    a = p.parse_args()
    try:
        run(a.can, a.sim.rstrip("/"), parse_expect(a.expect))
    except ContractError as e:
        print(f"FAIL: {e}", file=sys.stderr)
        return 1
    print("ok: 0x1000, 0x1018, 0x2000, 0x1008 (segmented), 0x6064 and aborts 0x06020000, 0x06090011, 0x06010002, 0x06090030")
    return 0


if __name__ == "__main__":
    sys.exit(main())
