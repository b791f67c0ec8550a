"""motion-ctrl's Modbus register map (DESIGN.md §2.2, docs/protocol.md §2) checked by pymodbus, a client this project did not write.

Run against a real motion-ctrl with real drives (drive-sim) on its bus; no
master-pc may be connected, as this script writes the setpoint block itself.
tests/field_independent.rs starts the processes and runs it:

    python modbus_contract.py --modbus 127.0.0.1:1502 --joints 6

Exit status 0 when every check holds; otherwise the first failed check is
printed with what was expected and what came back.
"""

import argparse
import sys
import time

from pymodbus.client import ModbusTcpClient
from pymodbus.pdu import ExceptionResponse

UNIT = 1
# Feedback block (input registers 0–73, holding 1000–1073).
FB_LEN = 74
MIRROR = 1000
ST_ALL_ENABLED, ST_FAULT, ST_QUICK_STOP, ST_BUS_OK = 1, 2, 4, 8
ST_WATCHDOG, ST_TARGET_REACHED, ST_BRAKES = 16, 32, 64
# Setpoint block (holding registers 0–41).
CMD, MODE, SEQ, JOINTS = 0, 1, 2, 3
CMD_ENABLE, CMD_QUICK_STOP, CMD_FAULT_RESET, CMD_HALT = 1, 2, 4, 8
FAULT_MASTER_WATCHDOG = 1

ILLEGAL_FUNCTION, ILLEGAL_ADDRESS, ILLEGAL_VALUE, DEVICE_BUSY = 1, 2, 3, 6


class ContractError(Exception):
    """A check of the contract failed."""


def check(cond, what):
    if not cond:
        raise ContractError(what)


def i32(hi, lo):
    v = (hi << 16) | lo
    return v - (1 << 32) if v & 0x8000_0000 else v


def split(v):
    v &= 0xFFFF_FFFF
    return [v >> 16, v & 0xFFFF]


def cia402_state(sw):
    """The CiA 402 power state a statusword reports (the profile's bit patterns)."""
    if sw & 0x4F == 0x00:
        return "not_ready_to_switch_on"
    if sw & 0x4F == 0x40:
        return "switch_on_disabled"
    if sw & 0x6F == 0x21:
        return "ready_to_switch_on"
    if sw & 0x6F == 0x23:
        return "switched_on"
    if sw & 0x6F == 0x27:
        return "operation_enabled"
    if sw & 0x6F == 0x07:
        return "quick_stop_active"
    if sw & 0x4F == 0x0F:
        return "fault_reaction_active"
    if sw & 0x4F == 0x08:
        return "fault"
    return "unknown"


def regs(r, what):
    check(not r.isError(), f"{what}: expected registers, got {r}")
    return list(r.registers)


def exception_of(r, code, what):
    check(
        isinstance(r, ExceptionResponse) and r.exception_code == code,
        f"{what}: expected exception {code:02}, got {r}",
    )


class Feedback:
    """The feedback block decoded as DESIGN.md §2.2 lays it out."""

    def __init__(self, words, joints):
        check(len(words) == FB_LEN, f"feedback block has {len(words)} registers, expected {FB_LEN}")
        self.words = words
        self.status, self.fault, self.last_seq, self.cycle = words[0:4]
        self.found, self.load = words[4], words[5]
        self.joints = []
        for j in range(joints):
            b = 10 + 8 * j
            self.joints.append(
                {
                    "position_urad": i32(words[b], words[b + 1]),
                    "velocity_urad_s": i32(words[b + 2], words[b + 3]),
                    "torque_mnm": i32(words[b + 4], words[b + 5]),
                    "statusword": words[b + 6],
                    "error": words[b + 7],
                    "state": cia402_state(words[b + 6]),
                }
            )

    def __repr__(self):
        return f"status {self.status:#06x}, fault {self.fault}, drives {self.states()}"

    def states(self):
        return [j["state"] for j in self.joints]


def connect(host, port):
    c = ModbusTcpClient(host, port=port, timeout=3, retries=0)
    check(c.connect(), f"cannot connect to motion-ctrl's Modbus server at {host}:{port}")
    return c


def feedback(c, joints):
    return Feedback(regs(c.read_input_registers(0, count=FB_LEN, device_id=UNIT), "FC04 0–73"), joints)


def wait(what, timeout_s, probe, step_s=0.02):
    deadline = time.monotonic() + timeout_s
    last = None
    while time.monotonic() < deadline:
        ok, last = probe()
        if ok:
            return last
        time.sleep(step_s)
    raise ContractError(f"{what} not seen within {timeout_s} s; last: {last}")


def run(host, port, joints):
    a = connect(host, port)
    # The bus boots: bus ok, every joint found, brakes on, no fault.
    fb = wait(
        "bus ok (status bit 3) with every joint found",
        60,
        lambda: (lambda f: (f.status & ST_BUS_OK and f.found == joints, vars(f)))(feedback(a, joints)),
    )
    fb = feedback(a, joints)
    check(fb.fault == 0, f"fault code {fb.fault} after boot, expected 0")
    check(fb.status & ST_BRAKES, f"status {fb.status:#06x}: brakes engaged (bit 6) expected at rest")
    check(not fb.status & ST_ALL_ENABLED, f"status {fb.status:#06x}: nothing enabled yet")
    check(0 < fb.load <= 1000, f"bus load {fb.load} (0.1 %) outside (0, 100 %]")
    for j, jf in enumerate(fb.joints):
        check(
            jf["state"] in ("switch_on_disabled", "ready_to_switch_on"),
            f"joint {j} drive statusword {jf['statusword']:#06x} ({jf['state']}) at rest",
        )
        check(jf["statusword"] & 0x0200, f"joint {j} statusword {jf['statusword']:#06x}: remote (bit 9) expected")
        check(abs(jf["position_urad"]) < 6_300_000, f"joint {j} position {jf['position_urad']} µrad is not an angle")
        check(jf["error"] == 0, f"joint {j} drive error {jf['error']:#06x} at rest")
    # The cycle counter counts.
    c0 = fb.cycle
    time.sleep(0.1)
    c1 = feedback(a, joints).cycle
    check((c1 - c0) & 0xFFFF > 10, f"cycle counter went {c0} → {c1} in 100 ms")

    # FC03 on the mirror reads the same block as FC04.
    mirror = regs(a.read_holding_registers(MIRROR, count=FB_LEN, device_id=UNIT), "FC03 1000–1073")
    check(len(mirror) == FB_LEN, f"mirror has {len(mirror)} registers")
    now = feedback(a, joints)
    for k in [0, 1, 4] + [16 + 8 * j for j in range(joints)]:
        check(mirror[k] == now.words[k], f"holding {MIRROR + k} = {mirror[k]} but input {k} = {now.words[k]}")
    part = regs(a.read_holding_registers(MIRROR + 4, count=1, device_id=UNIT), "FC03 1004")
    check(part == [joints], f"holding 1004 (joints found) = {part}")

    # FC06: one setpoint register.
    r = a.write_register(JOINTS, joints, device_id=UNIT)
    check(not r.isError(), f"FC06 joint count: {r}")
    check(regs(a.read_holding_registers(JOINTS, count=1, device_id=UNIT), "FC03 3") == [joints], "FC06 read back")

    # FC16: the command block and joint 0's setpoint (target = where it is, µrad, high word first).
    q0 = now.joints[0]["position_urad"]
    block = [0, 0, 100, joints] + [0] * 6 + split(q0) + split(0)
    r = a.write_registers(0, block, device_id=UNIT)
    check(not r.isError(), f"FC16 0–13: {r}")
    back = regs(a.read_holding_registers(0, count=14, device_id=UNIT), "FC03 0–13")
    check(back == block, f"FC16 read back {back}, wrote {block}")
    check(i32(back[10], back[11]) == q0, "a negative or large i32 survives the two registers")

    # FC23: write the sequence, read the feedback mirror, in one transaction.
    r = a.readwrite_registers(read_address=MIRROR, read_count=FB_LEN, write_address=SEQ, values=[101], device_id=UNIT)
    check(len(regs(r, "FC23")) == FB_LEN, "FC23 answers the whole feedback block")
    wait(
        "the sequence 101 accepted (feedback register 2)",
        5,
        lambda: (lambda f: (f.last_seq == 101, f.last_seq))(feedback(a, joints)),
    )

    # Exceptions: 01 for a function not served, 02 outside the map or on the
    # feedback block, 03 for a value out of range; each changes nothing.
    before = regs(a.read_holding_registers(0, count=42, device_id=UNIT), "FC03 0–41")
    exception_of(a.read_coils(0, count=1, device_id=UNIT), ILLEGAL_FUNCTION, "FC01 read coils")
    exception_of(a.read_holding_registers(42, count=1, device_id=UNIT), ILLEGAL_ADDRESS, "FC03 at 42")
    exception_of(a.read_holding_registers(999, count=2, device_id=UNIT), ILLEGAL_ADDRESS, "FC03 at 999–1000")
    exception_of(a.read_holding_registers(1073, count=2, device_id=UNIT), ILLEGAL_ADDRESS, "FC03 at 1073–1074")
    exception_of(a.read_input_registers(74, count=1, device_id=UNIT), ILLEGAL_ADDRESS, "FC04 at 74")
    exception_of(a.write_register(1000, 1, device_id=UNIT), ILLEGAL_ADDRESS, "FC06 to the feedback mirror")
    exception_of(a.write_registers(41, [0, 0], device_id=UNIT), ILLEGAL_ADDRESS, "FC16 across 41–42")
    exception_of(a.write_register(MODE, 2, device_id=UNIT), ILLEGAL_VALUE, "FC06 mode 2")
    exception_of(a.write_register(JOINTS, 9, device_id=UNIT), ILLEGAL_VALUE, "FC06 joint count 9")
    exception_of(a.write_register(CMD, 0x0100, device_id=UNIT), ILLEGAL_VALUE, "FC06 an undefined command bit")
    # (A quantity over 125 is exception 03 too, but pymodbus refuses to send one;
    # motion-ctrl's own tests send it.)
    exception_of(
        a.readwrite_registers(read_address=2000, read_count=1, write_address=SEQ, values=[555], device_id=UNIT),
        ILLEGAL_ADDRESS,
        "FC23 reading outside the map",
    )
    exception_of(
        a.readwrite_registers(read_address=MIRROR, read_count=FB_LEN, write_address=MODE, values=[7], device_id=UNIT),
        ILLEGAL_VALUE,
        "FC23 writing mode 7",
    )
    after = regs(a.read_holding_registers(0, count=42, device_id=UNIT), "FC03 0–41")
    check(after == before, f"refused requests changed the setpoints: {before} → {after}")

    # Exception 06: a second client reads, but may not write while the first holds the block.
    b = connect(host, port)
    check(feedback(b, joints).found == joints, "a second client reads the feedback")
    exception_of(b.write_register(SEQ, 200, device_id=UNIT), DEVICE_BUSY, "second writer FC06")
    exception_of(b.write_registers(0, block, device_id=UNIT), DEVICE_BUSY, "second writer FC16")
    exception_of(
        b.readwrite_registers(read_address=MIRROR, read_count=FB_LEN, write_address=SEQ, values=[200], device_id=UNIT),
        DEVICE_BUSY,
        "second writer FC23",
    )
    exception_of(b.write_register(MODE, 2, device_id=UNIT), ILLEGAL_VALUE, "second writer's bad value is still 03")
    check(
        regs(a.read_holding_registers(SEQ, count=1, device_id=UNIT), "FC03 2") == [101],
        "the busy refusals changed nothing",
    )
    # The holder disconnects: the block is free.
    a.close()
    wait(
        "the second client's write accepted once the holder disconnected",
        5,
        lambda: (lambda r: (not r.isError(), str(r)))(b.write_register(SEQ, 201, device_id=UNIT)),
    )
    # The holder goes silent for over 1 s: a third client takes it over, and the old one is refused.
    c = connect(host, port)
    exception_of(c.write_register(SEQ, 300, device_id=UNIT), DEVICE_BUSY, "third writer while the second holds")
    time.sleep(1.3)
    r = c.write_register(SEQ, 301, device_id=UNIT)
    check(not r.isError(), f"a writer after 1.3 s of the holder's silence: {r}")
    exception_of(b.write_register(SEQ, 202, device_id=UNIT), DEVICE_BUSY, "the silent old holder is now the second writer")
    b.close()

    # Enable through the map, then freeze the sequence: motion-ctrl's
    # watchdog quick-stops every drive, brakes engage, fault 1 latches; a
    # fault-reset rising edge clears it.
    seq = [400]

    def transact(cmd, mode=0, targets=None):
        seq[0] = (seq[0] + 1) & 0xFFFF
        values = [cmd, mode, seq[0], joints]
        if targets is not None:
            # Registers 4–9 are unused; then per joint target and feed-forward (µrad, µrad/s).
            values += [0] * 6
            for t in targets:
                values += split(t) + split(0)
        r = c.readwrite_registers(
            read_address=MIRROR, read_count=FB_LEN, write_address=0, values=values, device_id=UNIT
        )
        return Feedback(regs(r, "FC23 cycle"), joints)

    transact(0)
    fb = wait(
        "every drive operation enabled and status bit 0 after the enable bit rose",
        20,
        lambda: (lambda f: (f.status & ST_ALL_ENABLED and not f.status & ST_BRAKES, f))(transact(CMD_ENABLE)),
        step_s=0.005,
    )
    check(fb.states() == ["operation_enabled"] * joints, f"drive states {fb.states()}")
    check(fb.fault == 0, f"fault {fb.fault} while enabled")
    for j, jf in enumerate(fb.joints):
        check(jf["statusword"] & 0x1000, f"joint {j} statusword {jf['statusword']:#06x}: CSP following target (bit 12)")
    # Mode 1 (cyclic position): the last joint 0.2 rad on, the others where they are.
    targets = [jf["position_urad"] for jf in fb.joints]
    targets[-1] += 200_000
    fb = wait(
        f"joint {joints - 1} at its target {targets[-1]} µrad with status bit 5 (target reached)",
        30,
        lambda: (
            lambda f: (
                abs(f.joints[-1]["position_urad"] - targets[-1]) < 2_000 and f.status & ST_TARGET_REACHED,
                f.joints[-1]["position_urad"],
            )
        )(transact(CMD_ENABLE, 1, targets)),
        step_s=0.005,
    )
    print(f"moved joint {joints - 1} to {fb} µrad (target {targets[-1]})")
    # Freeze: no more writes, only reads.
    fb = wait(
        "the master watchdog: fault 1, status bits 1, 2, 4 and 6, every drive stopped",
        10,
        lambda: (
            lambda f: (
                f.fault == FAULT_MASTER_WATCHDOG
                and f.status & (ST_FAULT | ST_QUICK_STOP | ST_WATCHDOG | ST_BRAKES)
                == (ST_FAULT | ST_QUICK_STOP | ST_WATCHDOG | ST_BRAKES)
                and all(s in ("quick_stop_active", "switch_on_disabled") for s in f.states()),
                f,
            )
        )(feedback(c, joints)),
    )
    # Nothing resumes by itself, not even with enable still written and the sequence alive again.
    for _ in range(20):
        fb = transact(CMD_ENABLE)
        time.sleep(0.005)
    check(fb.fault == FAULT_MASTER_WATCHDOG and not fb.status & ST_ALL_ENABLED, f"still tripped: {fb.fault}, {fb.status:#06x}")
    wait(
        "fault cleared by a fault-reset rising edge",
        10,
        lambda: (lambda f: (f.fault == 0 and not f.status & ST_WATCHDOG, f))(transact(CMD_FAULT_RESET)),
        step_s=0.005,
    )
    transact(0)
    c.close()


def main():
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--modbus", required=True, help="motion-ctrl's Modbus address, host:port")
    p.add_argument("--joints", type=int, default=6, help="joints on the bus")
    a = p.parse_args()
    host, port = a.modbus.rsplit(":", 1)
    try:
        run(host, int(port), a.joints)
    except ContractError as e:
        print(f"FAIL: {e}", file=sys.stderr)
        return 1
    print("ok: FC03, FC04, FC06, FC16, FC23 and exceptions 01, 02, 03, 06 as specified; watchdog trip and reset through the map")
    return 0


if __name__ == "__main__":
    sys.exit(main())
