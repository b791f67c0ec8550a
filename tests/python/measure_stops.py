"""Measures two stopping times of the field level (a measurement, not a test; figures in docs/field.md).

1. A drive's loss of SYNC/RPDO/heartbeat → its brake engaged: motion-ctrl is
   frozen (SIGSTOP) while every drive is enabled; from the last SYNC on the
   bus to each drive's EMCY 0x8250 and to every brake engaged in drive-sim's
   plant (/api/state, polled).
2. The master's sequence freezing → quick stop on all drives: master-pc is
   frozen (SIGSTOP); from the freeze to the first RPDO1 with Quick stop
   (controlword 0x0002) for every drive, to every drive's TPDO1 reporting
   Quick stop active, and to every brake engaged. The master's last write
   comes up to one master cycle (2 ms) before the freeze.

It starts `modarm up` itself with the design's watchdogs (3 cycles, 20 ms):

    python measure_stops.py --modarm target/release/modarm --reps 10
"""

import argparse
import http.client
import json
import os
import signal
import socket
import statistics
import struct
import subprocess
import sys
import threading
import time

from udpcan import UdpCanBus

TOKEN = "measure-token-5c1d"


class Bus(threading.Thread):
    """Every frame on the bus with the kernel's arrival time (time.time())."""

    def __init__(self, spec):
        super().__init__(daemon=True)
        self.bus = UdpCanBus(spec)
        self.lock = threading.Lock()
        self.frames = []
        self.running = True

    def run(self):
        while self.running:
            m = self.bus.recv(0.1)
            if m is not None:
                with self.lock:
                    self.frames.append((m.timestamp, m.arbitration_id, bytes(m.data)))

    def since(self, t):
        with self.lock:
            return [f for f in self.frames if f[0] >= t]

    def before(self, t):
        with self.lock:
            return [f for f in self.frames if f[0] < t]

    def clear(self):
        with self.lock:
            self.frames = []


class Master:
    """An operator on master-pc's NDJSON link."""

    def __init__(self, addr):
        host, port = addr.rsplit(":", 1)
        self.sock = socket.create_connection((host, int(port)))
        self.file = self.sock.makefile("rw", encoding="utf-8", newline="\n")
        self.next_id = 1
        self.send({"type": "hello", "protocol": 1, "client": "measure", "token": TOKEN, "role": "operator"})
        w = json.loads(self.file.readline())
        assert w["type"] == "welcome", w
        self.telemetry = None
        self.responses = {}
        self.cv = threading.Condition()
        threading.Thread(target=self.read, daemon=True).start()

    def send(self, msg):
        self.file.write(json.dumps(msg) + "\n")
        self.file.flush()

    def read(self):
        for line in self.file:
            m = json.loads(line)
            with self.cv:
                if m["type"] == "telemetry":
                    self.telemetry = m
                elif m["type"] == "response":
                    self.responses[m["id"]] = m
                self.cv.notify_all()

    def request(self, op, args=None, timeout=20):
        i = self.next_id
        self.next_id += 1
        self.send({"type": "request", "id": i, "op": op, "args": args or {}})
        with self.cv:
            self.cv.wait_for(lambda: i in self.responses, timeout)
            return self.responses.get(i)

    def wait_state(self, state, timeout=30):
        with self.cv:
            ok = self.cv.wait_for(lambda: self.telemetry is not None and self.telemetry["state"] == state, timeout)
        if not ok:
            raise RuntimeError(f"state {state} not reached; last telemetry {self.telemetry}")


class Plant:
    def __init__(self, url):
        host, port = url.replace("http://", "").rsplit(":", 1)
        self.conn = http.client.HTTPConnection(host, int(port), timeout=5)

    def brakes(self):
        self.conn.request("GET", "/api/state")
        s = json.loads(self.conn.getresponse().read())
        return [j["brake_engaged"] for j in s["joints"]]

    def wait_brakes(self, engaged, timeout=10):
        deadline = time.monotonic() + timeout
        while time.monotonic() < deadline:
            b = self.brakes()
            if all(x == engaged for x in b):
                return time.time()
        raise RuntimeError(f"brakes not all {engaged} within {timeout} s")


def enable(master, plant):
    for _ in range(5):
        master.request("reset")
        time.sleep(0.3)
        r = master.request("enable")
        if r and r.get("ok"):
            try:
                master.wait_state("enabled", 10)
                plant.wait_brakes(False)
                time.sleep(0.3)
                return
            except RuntimeError:
                pass
        time.sleep(1.0)
    raise RuntimeError("could not enable the arm")


def freeze_until_braked(master, plant, pid):
    """Enables the arm, stops process `pid` (SIGSTOP) until every brake is on
    and 50 ms more, then continues it. (freeze time, brakes-on time), or None
    when the arm had stopped by itself before the freeze."""
    enable(master, plant)
    if any(plant.brakes()):
        return None
    t0 = time.time()
    os.kill(pid, signal.SIGSTOP)
    try:
        t_brake = plant.wait_brakes(True)
        time.sleep(0.05)
    finally:
        os.kill(pid, signal.SIGCONT)
    return t0, t_brake


def ms(x):
    return f"{x * 1000:.1f}"


def summary(name, values):
    v = sorted(values)
    if not v:
        return f"{name}: no samples"
    return f"{name}: n={len(v)} median {ms(statistics.median(v))} ms, min {ms(v[0])}, max {ms(v[-1])} ms"


def is_qsa(sw):
    return sw & 0x6F == 0x07


def start_up(modarm, env, can, log):
    """Starts `modarm up` on free ports and the bus `can`, its log in `log`;
    returns the process and its ready line (None if it exited before)."""
    up = subprocess.Popen(
        [modarm, "up", "--free-ports", "--json", "--can", can],
        env=env,
        stdout=subprocess.PIPE,
        stderr=open(log, "w"),
        text=True,
    )
    for line in up.stdout:
        try:
            m = json.loads(line)
        except ValueError:
            continue
        if m.get("ready"):
            return up, m
    return up, None


def main():
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--modarm", required=True)
    p.add_argument("--reps", type=int, default=10)
    a = p.parse_args()
    can = f"udp://239.255.74.{100 + os.getpid() % 100}:{46000 + os.getpid() % 1000}"
    env = dict(os.environ, MODARM_MASTER_TOKEN=TOKEN, MODARM_ADMIN_PASSWORD="measure-admin")
    env.pop("MODARM_WATCHDOG_CYCLES", None)
    env.pop("MODARM_SIM_RPDO_TIMEOUT_MS", None)
    env["MODARM_COLLISION_THRESHOLD_NM"] = "off"
    up, ready = start_up(a.modarm, env, can, "/tmp/measure_stops-up.log")
    try:
        pids = {p["service"]: p["pid"] for p in ready["processes"]}
        bus = Bus(can)
        bus.start()
        master = Master(ready["master"])
        plant = Plant(ready["drive_sim"])
        lost_emcy, lost_brake, lost_emcy_all = [], [], []
        freeze_rpdo, freeze_qsa, freeze_brake = [], [], []
        skipped = 0
        for rep in range(a.reps):
            # 1. The drives lose SYNC, RPDO1 and the master's heartbeat.
            frozen = freeze_until_braked(master, plant, pids["motion-ctrl"])
            if frozen is None:
                print(f"rep {rep}: the arm stopped by itself before the freeze; left out")
                skipped += 1
                continue
            t0, t_brake = frozen
            syncs = [f[0] for f in bus.before(t0 + 0.05) if f[1] == 0x080]
            last_sync = max(syncs)
            emcy = {}
            for t, cid, data in bus.since(last_sync):
                if 0x81 <= cid <= 0x86 and len(data) >= 2 and struct.unpack("<H", data[:2])[0] == 0x8250:
                    emcy.setdefault(cid - 0x80, t)
            for t in emcy.values():
                lost_emcy.append(t - last_sync)
            if len(emcy) == 6:
                lost_emcy_all.append(max(emcy.values()) - last_sync)
            lost_brake.append(t_brake - last_sync)
            print(f"rep {rep}: SYNC lost → EMCY 0x8250 on {len(emcy)} drives, brakes {ms(t_brake - last_sync)} ms")
            bus.clear()
            time.sleep(1.0)
            # 2. The master's sequence freezes.
            frozen = freeze_until_braked(master, plant, pids["master-pc"])
            if frozen is None:
                print(f"rep {rep}: the arm stopped by itself before the freeze; left out")
                skipped += 1
                continue
            t0, t_brake = frozen
            first_qs, first_qsa = {}, {}
            for t, cid, data in bus.since(t0):
                if 0x201 <= cid <= 0x206 and len(data) == 6 and struct.unpack("<H", data[:2])[0] == 0x0002:
                    first_qs.setdefault(cid - 0x200, t)
                if 0x181 <= cid <= 0x186 and len(data) == 8 and is_qsa(struct.unpack("<H", data[:2])[0]):
                    first_qsa.setdefault(cid - 0x180, t)
            if len(first_qs) == 6:
                freeze_rpdo.append(max(first_qs.values()) - t0)
            if len(first_qsa) == 6:
                freeze_qsa.append(max(first_qsa.values()) - t0)
            freeze_brake.append(t_brake - t0)
            print(
                f"rep {rep}: freeze → quick stop RPDO1 to {len(first_qs)} drives, "
                f"QSA from {len(first_qsa)}, brakes {ms(t_brake - t0)} ms"
            )
            bus.clear()
            time.sleep(1.0)
        print(f"repetitions left out (the arm had stopped by itself before the freeze): {skipped}")
        print(summary("SYNC lost → EMCY 0x8250 (each drive)", lost_emcy))
        print(summary("SYNC lost → EMCY 0x8250 (last of 6)", lost_emcy_all))
        print(summary("SYNC lost → every brake engaged (plant)", lost_brake))
        print(summary("sequence frozen → quick stop RPDO1 to all 6", freeze_rpdo))
        print(summary("sequence frozen → all 6 TPDO1 in quick stop active", freeze_qsa))
        print(summary("sequence frozen → every brake engaged (plant)", freeze_brake))
    finally:
        up.send_signal(signal.SIGTERM)
        up.wait(30)
    return 0


if __name__ == "__main__":
    sys.exit(main())
