#!/usr/bin/env python3
"""Checks a running modarm compose stack end to end: the console's API, network isolation, a plant crash.

Run by .ci/compose once every service is healthy. It talks to the stack only
through the console's published HTTP/WebSocket API, except where a check is
about the containers themselves (isolation probes run in a container's network
namespace with nsenter; the crash kills drive-sim's process by its host pid).
Prints one `check: PASS name` or `check: FAIL name: why` line per check and
exits non-zero when any failed.

The console's administrator password comes from --admin-password, else
MODARM_ADMIN_PASSWORD, else the env file the stack was started with
(MODARM_ENV_FILE, default docker/modarm.env).

Needs python3-websocket (websocket-client), root (nsenter) and the docker CLI.
"""

import argparse
import json
import os
import signal
import subprocess
import sys
import time
import urllib.error
import urllib.request

import websocket  # Debian: python3-websocket

TARGET = [0.3, -1.2, 1.0, 0.4, 0.5, -0.6]
SECOND_TARGET = [-0.2, -0.8, 0.6, 0.0, 0.3, 0.2]
# The servo holds a joint within a few encoder counts (12 µrad each).
TOLERANCE = 1e-4

results = []


def report(name, ok, why=""):
    results.append(ok)
    line = f"check: {'PASS' if ok else 'FAIL'} {name}"
    if not ok and why:
        line += f": {why}"
    print(line, flush=True)
    return ok


class CheckFailed(Exception):
    """A step whose failure makes the following steps meaningless."""


def http_json(url, timeout=5.0):
    with urllib.request.urlopen(url, timeout=timeout) as r:
        return r.status, json.loads(r.read().decode())


def http_post_json(url, body, timeout=10.0):
    """POSTs JSON: (status, parsed body, Set-Cookie header or None), for 4xx answers too."""
    req = urllib.request.Request(
        url,
        data=json.dumps(body).encode(),
        headers={"Content-Type": "application/json"},
        method="POST",
    )
    try:
        with urllib.request.urlopen(req, timeout=timeout) as r:
            return r.status, json.loads(r.read().decode()), r.headers.get("Set-Cookie")
    except urllib.error.HTTPError as e:
        text = e.read().decode()
        try:
            parsed = json.loads(text)
        except ValueError:
            parsed = {"raw": text}
        return e.code, parsed, e.headers.get("Set-Cookie")


def admin_password(given):
    """The first administrator's password: the flag, the environment, or the stack's env file."""
    if given:
        return given
    if os.environ.get("MODARM_ADMIN_PASSWORD"):
        return os.environ["MODARM_ADMIN_PASSWORD"]
    here = os.path.dirname(os.path.abspath(__file__))
    path = os.environ.get("MODARM_ENV_FILE") or os.path.join(here, "modarm.env")
    try:
        with open(path) as f:
            for line in f:
                key, _, value = line.strip().partition("=")
                if key == "MODARM_ADMIN_PASSWORD" and value:
                    return value
    except OSError as e:
        raise CheckFailed(f"cannot read the admin password from {path}: {e}; pass --admin-password") from e
    raise CheckFailed(f"{path} has no MODARM_ADMIN_PASSWORD; pass --admin-password")


def joints(t):
    return [j["q"] for j in t["joints"]]


def at(t, target):
    return all(abs(q - g) < TOLERANCE for q, g in zip(joints(t), target))


class Console:
    """One browser's WebSocket to the console: requests by id, the latest telemetry, events."""

    def __init__(self, base, cookie=None):
        # A browser sends its session cookie and the console's own origin.
        self.ws = websocket.create_connection(
            base.replace("http://", "ws://") + "/ws", timeout=1.0, cookie=cookie, origin=base
        )
        self.telemetry = None
        self.events = []
        self.responses = {}
        self.welcome = None
        self.next_id = 1

    def pump(self, budget):
        """Reads messages for at most `budget` seconds."""
        end = time.monotonic() + budget
        while time.monotonic() < end:
            try:
                text = self.ws.recv()
            except websocket.WebSocketTimeoutException:
                continue
            m = json.loads(text)
            kind = m.get("type")
            if kind == "telemetry":
                self.telemetry = m
            elif kind == "response":
                self.responses[m["id"]] = m
            elif kind == "event":
                self.events.append(m)
            elif kind == "welcome":
                self.welcome = m

    def wait(self, what, pred, timeout):
        """Pumps until `pred(self)` holds; raises CheckFailed after `timeout` seconds."""
        end = time.monotonic() + timeout
        while time.monotonic() < end:
            if pred(self):
                return
            self.pump(0.05)
        state = self.telemetry["state"] if self.telemetry else "no telemetry"
        raise CheckFailed(f"{what} not seen within {timeout} s (last state: {state})")

    def request(self, op, args, timeout=15.0):
        rid = self.next_id
        self.next_id += 1
        self.ws.send(json.dumps({"type": "request", "id": rid, "op": op, "args": args}))
        self.wait(f"the response to {op}", lambda c: rid in c.responses, timeout)
        return self.responses[rid]

    def wait_telemetry(self, what, pred, timeout):
        self.wait(what, lambda c: c.telemetry is not None and pred(c.telemetry), timeout)
        return self.telemetry


def step(name, fn):
    """Runs one check; a failure is reported and re-raised to end the scenario."""
    try:
        fn()
    except CheckFailed as e:
        report(name, False, str(e))
        raise
    except Exception as e:  # a broken socket or a malformed answer is a failed check too
        report(name, False, f"{type(e).__name__}: {e}")
        raise CheckFailed(str(e)) from e
    report(name, True)


def expect_ok(response, op):
    if not response.get("ok"):
        raise CheckFailed(f"{op} refused: {json.dumps(response.get('error'))}")
    return response.get("result", {})


def inspect(container):
    out = subprocess.run(
        ["docker", "inspect", container], check=True, capture_output=True, text=True
    ).stdout
    return json.loads(out)[0]


def addresses(container):
    """The container's IPv4 address on each of its networks, by network name."""
    nets = inspect(container)["NetworkSettings"]["Networks"]
    return {name: n["IPAddress"] for name, n in nets.items()}


PROBE = (
    "import socket,sys\n"
    "s=socket.socket();s.settimeout(2.0)\n"
    "try:\n s.connect((sys.argv[1],int(sys.argv[2])));print('connected')\n"
    "except OSError as e:\n print(type(e).__name__+': '+str(e));sys.exit(1)\n"
)


def tcp_probe(from_container, ip, port):
    """A TCP connect from inside `from_container`'s network namespace: (connected, what happened)."""
    pid = inspect(from_container)["State"]["Pid"]
    r = subprocess.run(
        ["nsenter", "-t", str(pid), "-n", sys.executable, "-c", PROBE, ip, str(port)],
        capture_output=True,
        text=True,
        timeout=10,
    )
    return r.returncode == 0, (r.stdout + r.stderr).strip()


def prioritise(container, nice):
    """Sets every thread of the container's service to `nice`, as `modarm up` does on one host.

    The cycles are soft real-time (2 ms, a watchdog of 3 cycles); on a busy CI
    host at nice 0 the services miss enough deadlines to trip it. Threads
    started later inherit the value.
    """
    if nice == 0:
        return
    pid = inspect(container)["State"]["Pid"]
    for tid in os.listdir(f"/proc/{pid}/task"):
        try:
            os.setpriority(os.PRIO_PROCESS, int(tid), nice)
        except ProcessLookupError:
            pass  # a thread that ended meanwhile


def isolation(c, outsider):
    """Who reaches whom: the fieldbus and the plant API stay inside their networks."""
    mc, ds, mp = (addresses(c[s]) for s in ("motion-ctrl", "drive-sim", "master-pc"))
    probes = []
    for net, ip in mc.items():
        probes.append(("upper-hmi", f"motion-ctrl Modbus on {net}", ip, 502, False))
        probes.append((outsider, f"motion-ctrl Modbus on {net}", ip, 502, False))
    for net, ip in ds.items():
        probes.append(("master-pc", f"drive-sim API on {net}", ip, 7300, False))
        probes.append((outsider, f"drive-sim API on {net}", ip, 7300, False))
    # Controls: the probe does connect where the compose file says it may.
    fieldbus = [ip for net, ip in mc.items() if net.endswith("_fieldbus")]
    sim = [ip for net, ip in ds.items() if net.endswith("_sim")]
    hmi = [ip for net, ip in mp.items() if net.endswith("_hmi")]
    probes.append(("master-pc", "motion-ctrl Modbus on fieldbus (control)", fieldbus[0], 502, True))
    probes.append(("upper-hmi", "drive-sim API on sim (control)", sim[0], 7300, True))
    probes.append(("upper-hmi", "master-pc link on hmi (control)", hmi[0], 7100, True))
    for src, what, ip, port, want in probes:
        container = c.get(src, src)
        label = "an outside container" if src == outsider else src
        connected, detail = tcp_probe(container, ip, port)
        verb = "reaches" if want else "cannot reach"
        report(
            f"isolation: {label} {verb} {what} ({ip}:{port})",
            connected == want,
            f"{'connected' if connected else detail}",
        )
    for service, cid in c.items():
        ports = inspect(cid)["NetworkSettings"]["Ports"] or {}
        published = {p: b for p, b in ports.items() if b}
        want = {"8080/tcp"} if service == "upper-hmi" else set()
        report(
            f"isolation: {service} publishes {sorted(want) or 'no port'}",
            set(published) == want,
            f"publishes {published}",
        )


def ws_refusal(base, cookie=None, origin=None):
    """The HTTP status /ws answers with (101 when it accepts)."""
    try:
        ws = websocket.create_connection(
            base.replace("http://", "ws://") + "/ws", timeout=5.0, cookie=cookie, origin=origin
        )
    except websocket.WebSocketBadStatusException as e:
        return e.status_code
    ws.close()
    return 101


def scenario(base, c, outsider, nice, password):
    con = None
    cookie = None
    for cid in c.values():
        prioritise(cid, nice)
    # Before anything is enabled: the probes cost CPU, and no watchdog runs yet.
    isolation(c, outsider)

    def health():
        status, h = http_json(base + "/healthz")
        if status != 200 or h.get("status") != "ok":
            raise CheckFailed(f"console health {status}: {h}")

    step("console /healthz is ok", health)

    def wrong_password():
        status, body, set_cookie = http_post_json(
            base + "/api/login", {"user": "admin", "password": password + "-wrong"}
        )
        if status != 401 or body.get("error", {}).get("code") != "unauthorized" or set_cookie:
            raise CheckFailed(f"a wrong password got {status} {body} (cookie {set_cookie!r}), not 401 unauthorized")
        status = ws_refusal(base, origin=base)
        if status != 401:
            raise CheckFailed(f"/ws without a session answered {status}, not 401")

    step("log in: a wrong password is refused, and /ws needs a session", wrong_password)

    def log_in():
        nonlocal cookie
        status, body, set_cookie = http_post_json(
            base + "/api/login", {"user": "admin", "password": password}
        )
        if status != 200 or body.get("role") != "admin" or not set_cookie:
            raise CheckFailed(f"login as admin got {status} {body}")
        if "HttpOnly" not in set_cookie or "SameSite=Strict" not in set_cookie:
            raise CheckFailed(f"the session cookie is not HttpOnly and SameSite=Strict: {set_cookie}")
        cookie = set_cookie.split(";", 1)[0]
        status = ws_refusal(base, cookie=cookie, origin="http://elsewhere.example")
        if status != 403:
            raise CheckFailed(f"/ws from another origin answered {status}, not 403")

    step("log in as admin: a session cookie; /ws from another origin refused", log_in)

    def connect():
        nonlocal con
        con = Console(base, cookie)
        con.wait("the welcome", lambda x: x.welcome is not None, 10)
        if con.welcome.get("user") != "admin" or con.welcome.get("role") != "admin":
            raise CheckFailed(f"the welcome does not say admin/admin: {con.welcome}")

    step("console WebSocket welcomes the logged-in browser as admin", connect)

    step(
        "telemetry through the console: disabled after boot",
        lambda: con.wait_telemetry("state disabled", lambda t: t["state"] == "disabled", 30),
    )

    def enable():
        expect_ok(con.request("enable", {}), "enable")
        con.wait_telemetry(
            "every drive in operation_enabled",
            lambda t: t["state"] == "enabled"
            and all(j["drive"] == "operation_enabled" for j in t["joints"]),
            15,
        )

    step("enable: every drive operation_enabled", enable)

    def move(target):
        def run():
            expect_ok(con.request("move_j", {"target": target, "speed": 0.5}), "move_j")
            con.wait_telemetry(
                f"joints at {target}",
                lambda t: t["state"] == "enabled" and at(t, target),
                40,
            )
            status, state = http_json(base + "/api/state")
            if status != 200 or not at(state, target):
                raise CheckFailed(f"GET /api/state is not at the target: {state}")

        return run

    step("move_j: telemetry reaches the target (WebSocket and /api/state)", move(TARGET))

    ds = c["drive-sim"]
    restarts_before = inspect(ds)["RestartCount"]

    def crash():
        r = expect_ok(con.request("move_j", {"target": [0.0] * 6, "speed": 0.1}), "move_j")
        if r.get("duration_s", 0) < 2:
            raise CheckFailed(f"the move is too short to interrupt: {r}")
        con.wait_telemetry("state moving", lambda t: t["state"] == "moving", 5)
        time.sleep(0.5)
        if con.telemetry["state"] != "moving":
            raise CheckFailed(f"the move ended early: {con.telemetry['state']}")
        # A crash, not a `docker kill`: Docker treats a kill as a manual stop and
        # would not apply the restart policy.
        os.kill(inspect(ds)["State"]["Pid"], signal.SIGKILL)
        t = con.wait_telemetry(
            "state fault with drive_lost",
            lambda t: t["state"] == "fault"
            and any(f.startswith("drive_lost") for f in t["faults"]),
            10,
        )
        print(f"  console faults: {t['faults']}", flush=True)
        status, state = http_json(base + "/api/state")
        if state.get("state") != "fault":
            raise CheckFailed(f"GET /api/state says {state.get('state')}, not fault")

    step("drive-sim killed mid-motion: motion-ctrl reports drive_lost, master and console show fault", crash)

    def restarted():
        end = time.monotonic() + 60
        while time.monotonic() < end:
            i = inspect(ds)
            health = i["State"].get("Health", {}).get("Status")
            if i["RestartCount"] > restarts_before and i["State"]["Running"] and health == "healthy":
                prioritise(ds, nice)
                return
            time.sleep(0.5)
        raise CheckFailed(f"drive-sim not restarted and healthy within 60 s (restarts {i['RestartCount']}, health {health})")

    step("drive-sim restarted by its restart policy and healthy", restarted)

    def stays_stopped():
        # Nothing resumes by itself: the trip stays latched and no joint moves.
        end = time.monotonic() + 3
        while time.monotonic() < end:
            con.pump(0.1)
            t = con.telemetry
            if t["state"] != "fault":
                raise CheckFailed(f"state changed to {t['state']} without a command")
            if any(abs(j["dq"]) > 1e-3 for j in t["joints"]):
                raise CheckFailed(f"a joint moves without a command: {[j['dq'] for j in t['joints']]}")

    step("after the restart the system stays in fault, motionless, until reset", stays_stopped)

    def reset():
        expect_ok(con.request("reset", {}), "reset")
        con.wait_telemetry("state disabled", lambda t: t["state"] == "disabled", 15)

    step("reset: the system is disabled again", reset)
    step("enable after the crash: every drive operation_enabled", enable)
    step("a new move_j reaches its target", move(SECOND_TARGET))
    step("disable", lambda: expect_ok(con.request("disable", {}), "disable"))
    con.ws.close()


def main():
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--console", required=True, help="the console's base URL, e.g. http://127.0.0.1:8080")
    p.add_argument(
        "--container",
        action="append",
        default=[],
        metavar="SERVICE=ID",
        help="a service's container id (all four are needed)",
    )
    p.add_argument("--outsider", required=True, help="a running container outside the stack's networks")
    p.add_argument(
        "--nice",
        type=int,
        default=-10,
        help="niceness for the services' threads (modarm up's default; 0 leaves them alone)",
    )
    p.add_argument(
        "--admin-password",
        help="the console's admin password (default: MODARM_ADMIN_PASSWORD, else MODARM_ENV_FILE's)",
    )
    a = p.parse_args()
    c = dict(x.split("=", 1) for x in a.container)
    missing = {"upper-hmi", "master-pc", "motion-ctrl", "drive-sim"} - set(c)
    if missing:
        p.error(f"give --container for {sorted(missing)}")
    try:
        password = admin_password(a.admin_password)
        scenario(a.console.rstrip("/"), c, a.outsider, a.nice, password)
    except CheckFailed as e:
        if not results or results[-1]:
            report("the scenario could not go on", False, str(e))
    failed = results.count(False)
    print(f"check: {len(results) - failed} passed, {failed} failed", flush=True)
    sys.exit(1 if failed or not results else 0)


if __name__ == "__main__":
    main()
