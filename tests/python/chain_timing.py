"""Captures the bus during free moves and reports the chain's timing as joint 2 sees it (a measurement, not a test; figures in docs/performance.md).

It starts `modarm up` itself with tests/relaxed.env's settings (collision
stop off), enables the arm, runs two full-speed `move_j`s between two poses
while a listener on the bus records every SYNC, RPDO1 and TPDO1, and prints:

- joint 2's |tau_ext| from telemetry while moving (median, p99), N·m;
- when each RPDO1 goes out before the SYNC that applies it;
- joint 2's commanded acceleration from the RPDO1 targets' second
  differences (one encoder count a cycle² is 3 rad/s²);
- the step of joint 2's torque reading from one TPDO1 to the next, ‰ of
  rated: the kicks a drive gives when its interpolation is disturbed;
- the SYNC period's spread; and, with --show N, the bus around the N
  largest torque steps.

    python chain_timing.py --modarm target/debug/modarm --runs 3
"""

import argparse
import os
import statistics
import struct
import time

from measure_stops import Bus, Master, Plant, TOKEN, enable, start_up

COUNT_RAD = 2 * 3.141592653589793 / 524288
POSES = ([0.0, -0.3, 0.8, 0.0, 0.6, 0.0], [0.5, 0.5, 0.3, 0.3, 0.2, 0.3])


def pct(values, p):
    v = sorted(values)
    return v[min(len(v) - 1, int(p * len(v)))] if v else float("nan")


def relaxed_env():
    env = dict(os.environ, MODARM_MASTER_TOKEN=TOKEN, MODARM_ADMIN_PASSWORD="measure-admin")
    here = os.path.dirname(os.path.abspath(__file__))
    with open(os.path.join(here, "..", "relaxed.env")) as f:
        for line in f:
            line = line.strip()
            if line and not line.startswith("#") and "=" in line:
                k, v = line.split("=", 1)
                env[k] = v
    env["MODARM_COLLISION_THRESHOLD_NM"] = "off"
    return env


def one_run(modarm):
    can = f"udp://239.255.74.{100 + os.getpid() % 100}:{46000 + os.getpid() % 1000}"
    up, ready = start_up(modarm, relaxed_env(), can, "/tmp/chain_timing-up.log")
    try:
        if ready is None:
            raise RuntimeError("modarm up exited before it was ready; see /tmp/chain_timing-up.log")
        bus = Bus(can)
        bus.start()
        master = Master(ready["master"])
        plant = Plant(ready["drive_sim"])
        master.request("subscribe", {"rate_hz": 500})
        enable(master, plant)
        master.request("move_j", {"target": POSES[0], "speed": 1.0})
        master.wait_state("enabled", 30)
        bus.clear()
        t0 = time.time()
        taus = []
        for target in (POSES[1], POSES[0]):
            master.request("move_j", {"target": target, "speed": 1.0})
            time.sleep(0.05)
            while master.telemetry["state"] == "moving":
                taus.append(abs(master.telemetry["joints"][1]["tau_ext"]))
                time.sleep(0.002)
        return t0, taus, bus.since(t0)
    finally:
        up.terminate()
        up.wait(10)


def report(t0, taus, frames, show):
    sync = [t for t, c, _ in frames if c == 0x080]
    rpdo = [(t, struct.unpack("<i", d[2:6])[0]) for t, c, d in frames if c == 0x202 and len(d) >= 6]
    tpdo = [(t, struct.unpack("<h", d[6:8])[0]) for t, c, d in frames if c == 0x182 and len(d) >= 8]
    lead, j = [], 0
    for t, _ in rpdo:
        while j < len(sync) and sync[j] < t:
            j += 1
        if j < len(sync):
            lead.append((sync[j] - t) * 1e3)
    acc = [
        abs(rpdo[i + 1][1] - 2 * rpdo[i][1] + rpdo[i - 1][1]) * COUNT_RAD / 0.002**2
        for i in range(1, len(rpdo) - 1)
        if rpdo[i + 1][1] != rpdo[i][1]
    ]
    steps = [abs(tpdo[i + 1][1] - tpdo[i][1]) for i in range(len(tpdo) - 1)]
    period = [(sync[i + 1] - sync[i]) * 1e3 for i in range(len(sync) - 1)]
    print(f"joint 2 |tau_ext| while moving: median {statistics.median(taus):.2f} N·m, p99 {pct(taus, 0.99):.2f} (n={len(taus)})")
    print(f"RPDO1 before its SYNC: median {statistics.median(lead):.3f} ms, p1 {pct(lead, 0.01):.3f}, p99 {pct(lead, 0.99):.3f}")
    print(f"joint 2 commanded |acceleration| while moving: median {statistics.median(acc):.1f} rad/s², p99 {pct(acc, 0.99):.1f}, max {max(acc):.1f}")
    print(f"joint 2 torque step TPDO1 to TPDO1: median {statistics.median(steps):.0f} ‰, p99 {pct(steps, 0.99):.0f}, max {max(steps)}")
    print(f"SYNC period: p1 {pct(period, 0.01):.3f} ms, median {statistics.median(period):.3f}, p99 {pct(period, 0.99):.3f}")
    for i in sorted(range(len(steps)), key=lambda k: -steps[k])[:show]:
        at = tpdo[i][0]
        print(f"  torque step {steps[i]} ‰ at {at - t0:.4f} s:")
        for t, c, d in frames:
            if -0.009 < t - at < 0.007 and c in (0x080, 0x202, 0x182):
                what = {0x080: "SYNC", 0x202: "RPDO1", 0x182: "TPDO1"}[c]
                detail = "" if c == 0x080 else f" position {struct.unpack('<i', d[2:6])[0]}"
                if c == 0x182:
                    detail += f" torque {struct.unpack('<h', d[6:8])[0]} ‰"
                print(f"    {1e3 * (t - at):8.3f} ms {what}{detail}")


def main():
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--modarm", required=True)
    p.add_argument("--runs", type=int, default=3)
    p.add_argument("--show", type=int, default=0)
    a = p.parse_args()
    for run in range(a.runs):
        print(f"run {run + 1}:")
        report(*one_run(a.modarm), a.show)


if __name__ == "__main__":
    main()
