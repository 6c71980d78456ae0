#!/usr/bin/env python3
"""CPU cost of `tap serve` on the main job, measured against a baseline in the same session.

Starts the main job (config/pipeline.toml, real time) in its own domain, lets it settle, then
alternates phases of equal length: A (no bridge), B (tap serve with one client subscribed to every
topic and the scene, reading all of it), A again. For each phase it reads the CPU time
(utime + stime, /proc/PID/stat) of every pipeline process (the orchestrator with its recorder and
the seven services, pids from `orchestrator status --json`) and of the bridge, and prints them in
% of one core. The target: the bridge plus what it adds to the pipeline <= 5 % of one core.
The viewer's own CPU (the Python client) is reported apart: it is the viewer, not the bridge.

  python3 orchestrator/tap/bench/serve_cpu.py [--phase-s 20] [--bin-dir target/release]
"""

import argparse
import json
import os
import subprocess
import sys
import time

HZ = os.sysconf("SC_CLK_TCK")
ROOT = os.path.abspath(os.path.join(os.path.dirname(__file__), "../../.."))


def cpu_s(pid):
    try:
        with open(f"/proc/{pid}/stat") as f:
            fields = f.read().rsplit(")", 1)[1].split()
        return (int(fields[11]) + int(fields[12])) / HZ
    except (FileNotFoundError, ProcessLookupError):
        return None


def threads_cpu_s(pids):
    return sum(c for c in (cpu_s(p) for p in pids) if c is not None)


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("--phase-s", type=float, default=20.0)
    ap.add_argument("--settle-s", type=float, default=8.0)
    ap.add_argument("--bin-dir", default=os.path.join(ROOT, "target/release"))
    a = ap.parse_args()
    domain = f"servebench{os.getpid()}"
    env = dict(os.environ, BALLBOT_DOMAIN=domain, BALLBOT_LOG="warn")
    b = lambda n: os.path.join(a.bin_dir, n)
    orch = subprocess.Popen([b("orchestrator"), "--domain", domain], cwd=ROOT, env=env,
                            stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    procs = [orch]
    try:
        pids = None
        t0 = time.time()
        while time.time() - t0 < 60:
            r = subprocess.run([b("orchestrator"), "status", "--json", "--domain", domain],
                               cwd=ROOT, env=env, capture_output=True, text=True)
            try:
                st = json.loads(r.stdout)
                svc = st["services"]
                if len(svc) == 7 and all(s["state"] == "running" for s in svc):
                    pids = [orch.pid] + [s["pid"] for s in svc]
                    break
            except (ValueError, KeyError, TypeError):
                pass
            time.sleep(0.5)
        if pids is None:
            sys.exit("the main job did not come up")
        time.sleep(a.settle_s)

        def measure(extra):
            c0, e0, w0 = threads_cpu_s(pids), [threads_cpu_s([p]) for p in extra], time.time()
            time.sleep(a.phase_s)
            c1, e1, w1 = threads_cpu_s(pids), [threads_cpu_s([p]) for p in extra], time.time()
            wall = w1 - w0
            return 100 * (c1 - c0) / wall, [100 * (y - x) / wall for x, y in zip(e0, e1)]

        results = []
        base1, _ = measure([])
        results.append(("A no bridge", base1, None, None))
        serve = subprocess.Popen([b("tap"), "serve", "--port", "0"], cwd=ROOT, env=env,
                                 stdout=subprocess.DEVNULL, stderr=subprocess.PIPE, text=True)
        procs.append(serve)
        url = None
        while url is None:
            line = serve.stderr.readline()
            if not line:
                sys.exit("tap serve exited")
            if "on ws://" in line:
                url = line.split("on ws://")[1].split()[0]
        client = subprocess.Popen(
            [sys.executable, os.path.join(ROOT, "orchestrator/tap/tests/foxglove_client.py"),
             "ws://" + url, "--subscribe", "*", "--count-only", "--seconds", str(a.phase_s + 8)],
            stdout=subprocess.PIPE, text=True)
        procs.append(client)
        time.sleep(3)
        with_b, (bridge, viewer) = measure([serve.pid, client.pid])
        results.append(("B bridge + 1 client, every topic", with_b, bridge, viewer))
        out, _ = client.communicate(timeout=60)
        counts = json.loads(out).get("counts", {})
        serve.terminate()
        serve.wait(timeout=10)
        time.sleep(2)
        base2, _ = measure([])
        results.append(("A no bridge", base2, None, None))

        base = (base1 + base2) / 2
        print(f"main job, {a.phase_s:.0f} s per phase, CPU in % of one core")
        print(f"{'phase':<34} {'pipeline':>9} {'bridge':>8} {'viewer':>8}")
        for name, p, br, vw in results:
            f = lambda x: f"{x:8.1f}" if x is not None else f"{'-':>8}"
            print(f"{name:<34} {p:9.1f} {f(br)} {f(vw)}")
        # Conservative: a pipeline change below the baseline is noise, not a saving.
        added = max(0.0, with_b - base) + bridge
        print(f"client received {sum(counts.values())} messages on {len(counts)} channels "
              f"({sum(counts.values()) / (a.phase_s + 8):.0f}/s)")
        print(f"bridge process {bridge:.1f} %, pipeline change {with_b - base:+.1f} % "
              f"(baseline mean {base:.1f} %, spread {abs(base1 - base2):.1f} %)")
        print(f"added by the bridge (bridge + any pipeline increase): {added:.1f} % of one core (target <= 5 %); "
              f"ratio pipeline+bridge / baseline = {(with_b + bridge) / base:.3f}")
    finally:
        for p in reversed(procs):
            if p.poll() is None:
                p.terminate()
                try:
                    p.wait(timeout=10)
                except subprocess.TimeoutExpired:
                    p.kill()


if __name__ == "__main__":
    main()
