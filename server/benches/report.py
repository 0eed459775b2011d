#!/usr/bin/env python3
"""Regenerate the measured tables of BENCHMARKS.md at today's defaults.

Run through `./dev.sh report` (which builds the release binaries first):

    ./dev.sh report                        # every section
    ./dev.sh report --sections load        # only some: closed-loop, load, soak
    ./dev.sh report --draws 3 --dry-run    # fewer draws, print instead of writing

Each section runs the shipped binaries with their default configuration,
then replaces the text between `<!-- report:NAME -->` and
`<!-- /report:NAME -->` in BENCHMARKS.md with its tables. Each table is
stamped with the commit, the machine and the time it was measured. The
raw JSON of every run is kept under target/report/ for a closer look.
Progress goes to stderr.

Standard library only: the machine needs nothing beyond the Rust build.
"""

import argparse
import datetime
import json
import os
import re
import statistics
import subprocess
import sys
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[2]
SERVER = ROOT / "target" / "release" / "freepush-server"
CLIENT = ROOT / "target" / "release" / "freepush"
OUT = ROOT / "target" / "report"
REPORT = ROOT / "BENCHMARKS.md"
SECTIONS = ("closed-loop", "load", "soak")


def log(msg):
    print(f"[report {time.strftime('%H:%M:%S')}] {msg}", file=sys.stderr, flush=True)


def stamp():
    commit = subprocess.run(
        ["git", "rev-parse", "--short", "HEAD"], cwd=ROOT, capture_output=True, text=True
    ).stdout.strip()
    # Uncommitted changes to anything but the documents (this report
    # rewrites BENCHMARKS.md itself) make the figures another build's.
    dirty = subprocess.run(
        ["git", "status", "--porcelain", "--untracked-files=no", "--", ".", ":!*.md"],
        cwd=ROOT,
        capture_output=True,
        text=True,
    ).stdout.strip()
    cpu = "unknown CPU"
    try:
        for line in Path("/proc/cpuinfo").read_text().splitlines():
            if line.startswith("model name"):
                cpu = line.split(":", 1)[1].strip()
                break
    except OSError:
        pass
    load = os.getloadavg()[0]
    when = datetime.datetime.now(datetime.timezone.utc).strftime("%Y-%m-%d %H:%M UTC")
    suffix = " (with uncommitted changes)" if dirty else ""
    return (
        f"*Measured at `{commit}`{suffix}, {when}, on {os.cpu_count()} cores "
        f"({cpu}), load average {load:.1f} at the start.*"
    )


def run_json(args, name):
    """Run a command that prints one JSON object; keep its output."""
    OUT.mkdir(parents=True, exist_ok=True)
    t0 = time.monotonic()
    proc = subprocess.run(args, capture_output=True, text=True)
    if proc.returncode != 0:
        sys.exit(f"{' '.join(map(str, args))} failed ({proc.returncode}):\n{proc.stderr}")
    (OUT / f"{name}.json").write_text(proc.stdout)
    log(f"{name}: {time.monotonic() - t0:.0f} s")
    return json.loads(proc.stdout)


def fmt(x, digits=2):
    return "–" if x is None else f"{x:.{digits}f}"


def median(xs):
    xs = [x for x in xs if x is not None]
    return statistics.median(xs) if xs else None


# ---------- closed loop ----------


def bench(plant, rows, seed):
    return run_json(
        [str(SERVER), "bench", "--json", "--plant", plant, "--rows", rows, "--seed", str(seed)],
        f"bench-{plant}-{rows}-seed{seed}",
    )["scenarios"]


def delivery_table(runs):
    """Per scenario over draws: reached, median/worst time ratio, error, reroutes."""
    names = []
    for run in runs:
        for s in run:
            if s["name"] not in names:
                names.append(s["name"])
    lines = [
        "| scenario | reached | time ratio, median | worst | final error, median (m) | worst (m) | new routes | lateral RMSE / max (m) |",
        "| --- | --- | --- | --- | --- | --- | --- | --- |",
    ]
    for name in names:
        rs = [s for run in runs for s in run if s["name"] == name]
        reached = [s for s in rs if s["reached"]]
        ratios = [s["time_ratio"] for s in reached]
        errors = [s["final_error_m"] for s in rs]
        lateral = "–"
        if rs[0].get("lateral_rmse_m") is not None:
            lateral = (
                f"{max(s['lateral_rmse_m'] for s in rs):.3f} / "
                f"{max(s['lateral_max_m'] for s in rs):.3f}"
            )
        lines.append(
            f"| `{name}` | {len(reached)}/{len(rs)} | {fmt(median(ratios))} | "
            f"{fmt(max(ratios) if ratios else None)} | {fmt(median(errors), 3)} | "
            f"{fmt(max(errors), 3)} | {sum(s['reroutes'] for s in rs)} | {lateral} |"
        )
    return lines


def pose_summary(runs):
    """The pose goals within 60° of the heading, per draw (the bar's figures)."""
    lines = [
        "| draw (seed) | reached | median time ratio | largest | new routes |",
        "| --- | --- | --- | --- | --- |",
    ]
    for seed, run in runs:
        goals = [
            s for s in run if s.get("bearing_deg") is not None and abs(s["bearing_deg"]) <= 60.0
        ]
        reached = [s for s in goals if s["reached"]]
        ratios = [s["time_ratio"] for s in reached]
        lines.append(
            f"| {seed} | {len(reached)}/{len(goals)} | {fmt(median(ratios))} | "
            f"{fmt(max(ratios) if ratios else None)} | {sum(s['reroutes'] for s in goals)} |"
        )
    return lines


def latency_table(runs_by_plant):
    lines = [
        "| plant, rows | warm step p50, median over scenarios (ms) | warm p99, median (ms) | warm p99, worst (ms) | cold first step, median (ms) | longest step (ms) | iterations p50 |",
        "| --- | --- | --- | --- | --- | --- | --- |",
    ]
    for label, run in runs_by_plant:
        lines.append(
            f"| {label} | {fmt(median([s['solve_ms']['p50'] for s in run]), 1)} | "
            f"{fmt(median([s['solve_ms']['p99'] for s in run]), 1)} | "
            f"{fmt(max(s['solve_ms']['p99'] for s in run), 1)} | "
            f"{fmt(median([s['cold_solve_ms'] for s in run]), 1)} | "
            f"{fmt(max(s['max_server_time_ms'] for s in run), 1)} | "
            f"{fmt(median([s['iterations']['p50'] for s in run]), 0)} |"
        )
    return lines


def closed_loop(args):
    seeds = [100 * i for i in range(args.draws)]
    out = [stamp(), ""]
    latency_rows = []
    for plant in ("physics", "model"):
        nominal = bench(plant, "nominal", 0)
        realistic = [(seed, bench(plant, "realistic", seed)) for seed in seeds]
        latency_rows.append((f"{plant}, nominal", nominal))
        latency_rows.append((f"{plant}, realistic (seed 0)", realistic[0][1]))
        out += [
            f"**{plant.capitalize()} plant, realistic rows, {len(seeds)} draws "
            f"(seeds {seeds[0]}–{seeds[-1]}):** `freepush-server bench --plant {plant} "
            f"--rows realistic --seed S`",
            "",
            *delivery_table([r for _, r in realistic]),
            "",
            "Pose goals within 60° of the box's heading, per draw:",
            "",
            *pose_summary(realistic),
            "",
            f"**{plant.capitalize()} plant, nominal rows** (no noise, no delay, "
            f"the controller's own parameters; one run, as they draw nothing):",
            "",
            *delivery_table([nominal]),
            "",
        ]
    out += [
        "**Step latency** (solver wall time of each control step, 50 ms budget; "
        "from the same runs):",
        "",
        *latency_table(latency_rows),
    ]
    return out


# ---------- load and soak ----------


class Server:
    """A fresh `freepush-server serve` on a free loopback port."""

    def __init__(self):
        self.proc = subprocess.Popen(
            [str(SERVER), "serve", "--listen", "127.0.0.1:0"],
            stdout=subprocess.PIPE,
            stderr=subprocess.DEVNULL,
            text=True,
        )
        line = self.proc.stdout.readline()
        m = re.search(r"listening on (\S+)", line)
        if not m:
            self.proc.kill()
            sys.exit(f"the server did not start: {line!r}")
        self.address = "http://" + m.group(1)

    def workers_rss_mib(self):
        """Resident memory of the worker processes, MiB."""
        total = 0.0
        for child in Path(f"/proc/{self.proc.pid}/task").glob("*/children"):
            for pid in child.read_text().split():
                try:
                    for line in Path(f"/proc/{pid}/status").read_text().splitlines():
                        if line.startswith("VmRSS:"):
                            total += int(line.split()[1]) / 1024
                except OSError:
                    pass
        return total

    def stop(self):
        self.proc.terminate()
        try:
            self.proc.wait(timeout=20)
        except subprocess.TimeoutExpired:
            self.proc.kill()


def load_run(sessions, duration, name, server=None):
    own = server is None
    server = server or Server()
    try:
        report = run_json(
            [
                str(CLIENT),
                "load",
                "--server",
                server.address,
                "--sessions",
                str(sessions),
                "--duration",
                str(duration),
                "--json",
            ],
            name,
        )
    finally:
        if own:
            server.stop()
    return report


def p(summary, key):
    return summary.get(f"{key}_ms", summary.get(key))


def load(args):
    lines = [
        stamp(),
        "",
        f"`freepush load --sessions S --duration {args.load_duration:.0f}` (model plant, "
        "10 Hz, goals 1.5 m away, all robots starting at once), a fresh server each run:",
        "",
        "| robots asked | admitted | deadline misses | round trip p50 / p99 / max (ms) | server p99 (ms) | dropped |",
        "| --- | --- | --- | --- | --- | --- |",
    ]
    for sessions in (10, 20, 40):
        r = load_run(sessions, args.load_duration, f"load-{sessions}")
        rt = r["round_trip_ms"]
        lines.append(
            f"| {sessions} | {r['admitted']} | {100 * r['miss_share']:.2f} % | "
            f"{fmt(p(rt, 'p50'), 1)} / {fmt(p(rt, 'p99'), 1)} / {fmt(p(rt, 'max'), 1)} | "
            f"{fmt(p(r['server_ms'], 'p99'), 1)} | {r['dropped_observations']} |"
        )
    return lines


def soak(args):
    when = stamp()
    server = Server()
    try:
        time.sleep(2)
        start = server.workers_rss_mib()
        r = load_run(10, args.soak_duration, "soak", server)
        end = server.workers_rss_mib()
    finally:
        server.stop()
    return [
        when,
        "",
        f"10 robots for {args.soak_duration:.0f} s on one server "
        f"(`freepush load --sessions 10 --duration {args.soak_duration:.0f}`):",
        "",
        "| workers' resident memory at start (MiB) | at the end (MiB) | replies | deadline misses |",
        "| --- | --- | --- | --- |",
        f"| {start:.0f} | {end:.0f} | {r['replies']} | {100 * r['miss_share']:.2f} % |",
    ]


def splice(text, name, lines):
    begin, end = f"<!-- report:{name} -->", f"<!-- /report:{name} -->"
    pattern = re.compile(re.escape(begin) + ".*?" + re.escape(end), re.S)
    if not pattern.search(text):
        sys.exit(f"BENCHMARKS.md has no {begin} … {end} block")
    body = "\n".join([begin, *lines, end])
    return pattern.sub(lambda _: body, text)


def main():
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawTextHelpFormatter)
    ap.add_argument("--sections", default=",".join(SECTIONS), help="comma-separated: " + ", ".join(SECTIONS))
    ap.add_argument("--draws", type=int, default=7, help="realistic draws per plant (seeds 0, 100, …)")
    ap.add_argument("--load-duration", type=float, default=60.0, help="s per load run")
    ap.add_argument("--soak-duration", type=float, default=600.0, help="s of the soak run")
    ap.add_argument("--dry-run", action="store_true", help="print the tables instead of writing BENCHMARKS.md")
    args = ap.parse_args()
    wanted = [s.strip() for s in args.sections.split(",") if s.strip()]
    for s in wanted:
        if s not in SECTIONS:
            ap.error(f"unknown section {s!r} (choose from {', '.join(SECTIONS)})")
    if args.draws < 1:
        ap.error("--draws must be at least 1")
    for binary in (SERVER, CLIENT):
        if not binary.exists():
            sys.exit(f"{binary} is missing: run ./dev.sh report, which builds it")
    make = {"closed-loop": closed_loop, "load": load, "soak": soak}
    text = REPORT.read_text()
    for name in wanted:
        log(f"section {name}")
        lines = make[name](args)
        if args.dry_run:
            print("\n".join(lines) + "\n")
        else:
            text = splice(text, name, lines)
            REPORT.write_text(text)
            log(f"wrote section {name} of {REPORT.name}")


if __name__ == "__main__":
    main()
