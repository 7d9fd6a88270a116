"""The command line as a new user meets it (issue 14), through the real CLI: every bad input is one
line naming file / plan / field with exit 2 and nothing written; size limits refuse before
allocating; broken pipes are quiet; files honour the umask; --help shows defaults; the README's
own examples run; long runs show progress."""

from __future__ import annotations

import asyncio
import io
import json
import os
import re
import shlex
import shutil
import signal
import socket
import stat
import subprocess
import sys
import time
import warnings
from pathlib import Path

import numpy as np
import pytest
import yaml

from utm4d import cli, demo, plans, progress
from utm4d.cli import build_parser, main

from quickmock import quick_sim_args  # the status-line test's mock: quick take-off and landing

ROOT = Path(__file__).resolve().parents[1]
PLANS = ROOT / "flightplans"
ENV = {**os.environ, "PYTHONPATH": str(ROOT) + os.pathsep + os.environ.get("PYTHONPATH", "")}
OK_PLAN = "id: ok\nmax_speed: 5\nwaypoints: [[0, 0, 10, 0], [1, 0, 10, 5]]\n"


def run(argv, capsys):
    rc = main([str(a) for a in argv])
    out, err = capsys.readouterr()
    return rc, out, err


def one_line(err: str) -> str:
    lines = err.strip().splitlines()
    assert len(lines) == 1, err
    assert lines[0].startswith("utm4d: error: "), lines[0]
    assert "Traceback" not in err and "Value error" not in err
    return lines[0]


# ---------------------------------------------------------------------------------------------
# bad plan files: one line naming the file and field, saying what to write instead

BAD_FILES = [
    ("empty_scenario", "plans: []\n", ["plans: empty list", "at least one plan"]),
    ("plan_not_plans", "plan:\n  - " + OK_PLAN.replace("\n", "\n    ").rstrip() + "\n",
     ["plan: unknown key", "did you mean 'plans'"]),
    ("yaml11_exponent", "id: a\nmax_speed: 5\nwaypoints: [[0, 0, 10, 0], [1, 0, 10, 1e2]]\n",
     ["plan a", "waypoints[1].t", "'1e2'", "YAML 1.1", "1.0e+2"]),
    ("misspelt_max_speed", "id: a\nmax_sped: 5\nwaypoints: [[0, 0, 10, 0], [1, 0, 10, 5]]\n",
     ["plan a", "max_sped: unknown key", "did you mean 'max_speed'"]),
    ("misspelt_priority", "id: a\npriorty: 1\nmax_speed: 5\nwaypoints: [[0, 0, 10, 0], [1, 0, 10, 5]]\n",
     ["plan a", "priorty: unknown key", "did you mean 'priority'"]),
    ("misspelt_in_scenario", "plans:\n  - id: a\n    max_sped: 5\n    waypoints: [[0, 0, 10, 0], [1, 0, 10, 5]]\n",
     ["plan a", "max_sped", "did you mean 'max_speed'"]),
    ("misspelt_origin", "id: a\nmax_speed: 5\norigin: {lat: 1, lng: 2}\nwaypoints: [[0, 0, 10, 0], [1, 0, 10, 5]]\n",
     ["plan a", "origin.lng: unknown key", "did you mean 'lon'"]),
    ("empty_file", "", ["file: empty", "plans: [...]"]),
    ("comments_only", "# nothing yet\n", ["file: empty"]),
    ("top_level_list", "- " + OK_PLAN.replace("\n", "\n  ").rstrip() + "\n", ["a list at the top level", "plans:"]),
    ("non_ascii_id", "id: ünï\nmax_speed: 5\nwaypoints: [[0, 0, 10, 0], [1, 0, 10, 5]]\n",
     ["id: 'ünï' is not a valid id", "ASCII", "'uni'"]),
    ("numeric_id", "id: 7\nmax_speed: 5\nwaypoints: [[0, 0, 10, 0], [1, 0, 10, 5]]\n", ["id: expected text", "id: '7'"]),
    ("missing_id", "max_speed: 5\nwaypoints: [[0, 0, 10, 0], [1, 0, 10, 5]]\n", ["id: missing", "id: uav0"]),
    ("missing_max_speed", "id: a\nwaypoints: [[0, 0, 10, 0], [1, 0, 10, 5]]\n", ["plan a", "max_speed: missing", "4.0"]),
    ("text_max_speed", "id: a\nmax_speed: fast\nwaypoints: [[0, 0, 10, 0], [1, 0, 10, 5]]\n", ["plan a", "max_speed", "'fast'"]),
    ("params_nan", "params: {delta: .nan}\nplans:\n  - " + OK_PLAN.replace("\n", "\n    ").rstrip() + "\n",
     ["params.delta", "finite"]),
    ("params_without_plans", "params: {delta: 10}\n", ["plans: missing"]),
    ("waypoint_misspelt_key", "id: a\nmax_speed: 5\nwaypoints:\n  - {x: 0, y: 0, z: 10, t: 0}\n  - {x: 1, y: 0, z: 10, time: 5}\n",
     ["plan a", "waypoints[1]", "unknown key 'time'"]),
    ("huge_span", "id: big\nmax_speed: 5\nwaypoints: [[0, 0, 10, 0], [1, 0, 10, 1.0e+12]]\n",
     ["plan big", "waypoints", "2e+11 waypoints", "1,000,000", "MAX_PLAN_WAYPOINTS", "--tau"]),
    ("absurd_span", "id: big\nmax_speed: 5\nwaypoints: [[0, 0, 10, -1.0e+300], [1, 0, 10, 1.0e+300]]\n",
     ["plan big", "MAX_PLAN_WAYPOINTS"]),
]


@pytest.mark.parametrize("command", ["detect", "resolve"])
@pytest.mark.parametrize("name,text,fragments", BAD_FILES, ids=[b[0] for b in BAD_FILES])
def test_bad_file_is_one_line_exit_2_nothing_written(tmp_path, capsys, command, name, text, fragments):
    bad = tmp_path / f"{name}.yaml"
    bad.write_text(text)
    out_dir = tmp_path / "out"
    argv = [command, bad] + (["-o", out_dir] if command == "resolve" else [])
    t0 = time.monotonic()
    rc, out, err = run(argv, capsys)
    assert time.monotonic() - t0 < 5  # the size guard refuses before allocating anything
    assert rc == 2 and out == ""
    line = one_line(err)
    assert str(bad) in line
    for f in fragments:
        assert f in line, (f, line)
    assert not out_dir.exists()


def test_traffic_size_limit_names_the_numbers(tmp_path, capsys, monkeypatch):
    monkeypatch.setattr(plans, "MAX_TRAFFIC_WAYPOINTS", 50)
    f = tmp_path / "s.yaml"
    f.write_text(yaml.safe_dump({"plans": [
        {"id": f"d{i}", "max_speed": 20, "waypoints": [[0, 10 * i, 50, 0], [100, 10 * i, 50, 50]]} for i in range(6)]}))
    rc, out, err = run(["detect", f, "--tau", "5"], capsys)
    assert rc == 2 and out == ""
    line = one_line(err)
    assert str(f) in line and "6 plans" in line and "72 waypoints" in line and "limit of 50" in line


def test_duplicate_ids_say_why(tmp_path, capsys):
    """A directory is one airspace: the shipped flightplans/ holds uav0 twice (the scenario and uav0.yaml)."""
    rc, _, err = run(["detect", PLANS], capsys)
    line = one_line(err)
    assert rc == 2 and "duplicate id" in line and "one airspace" in line and "scenario_crossing.yaml" in line


# ---------------------------------------------------------------------------------------------
# bad options: one line naming the option (argparse's errors too), exit 2, no warnings

BAD_OPTIONS = [
    (["detect", PLANS / "uav0.yaml", "--tau", "nan"], "argument --tau: expected a positive number of seconds, got 'nan'"),
    (["detect", PLANS / "uav0.yaml", "--tau", "inf"], "argument --tau"),
    (["detect", PLANS / "uav0.yaml", "--tau", "-1"], "argument --tau"),
    (["detect", PLANS / "uav0.yaml", "--delta", "nan"], "argument --delta: expected a positive number of metres"),
    (["detect", PLANS / "uav0.yaml", "--cell", "nan"], "--cell: expected positive numbers"),
    (["detect", PLANS / "uav0.yaml", "--mode", "fast"], "argument --mode: invalid choice"),
    (["resolve", PLANS / "uav0.yaml", "-o", "{out}", "--tau", "nan"], "argument --tau"),
    (["resolve", PLANS / "uav0.yaml", "-o", "{out}", "--delta", "inf"], "argument --delta"),
    (["resolve", PLANS / "uav0.yaml"], "the following arguments are required: -o/--out"),
    (["track", PLANS / "single.yaml", "--rate", "inf"], "argument --rate"),
    (["track", PLANS / "single.yaml", "--wind", "nan"], "argument --wind"),
    (["track", PLANS / "single.yaml", "--follower-option", "k_pos=1", "--follower", "carrot"],
     "--follower-option 'k_pos=1': carrot has no option 'k_pos'"),
    (["track", PLANS / "single.yaml", "--follower-option", "drag"], "--follower-option 'drag': expected NAME=VALUE"),
    (["fly", PLANS / "uav0.yaml", "--follower-option", "drag=fast"], "--follower-option 'drag=fast': expected a number"),
    (["fly", PLANS / "uav0.yaml", "--follower-option", "drag=nan"], "expected a finite number"),
    (["fly", PLANS / "uav0.yaml", "--connect", "bogus://x"], "--connect: 'bogus://x' is not a MAVSDK connection URL"),
    (["fly", PLANS / "uav0.yaml", "--connect", "udpin://0.0.0.0"], "expected udpin://HOST:PORT"),
    (["fly", PLANS / "uav0.yaml", "--connect", "udpin://0.0.0.0:99999"], "port 1-65535"),
    (["fly", PLANS / "uav0.yaml", "--connect-timeout", "nan"], "argument --connect-timeout"),
    (["serve", "--delta", "-5"], "argument --delta: expected a positive number of metres, got '-5'"),
    (["serve", "--tau", "nan"], "argument --tau"),
    (["serve", "--horizon", "1", "--tau", "5"], "--horizon: expected seconds >= --tau, got 1.0"),
    (["bench", "--repeat", "0"], "expected a whole number >= 1, got '0'"),
    (["bench", "--density", "nan"], "argument --density"),
    (["export", PLANS / "uav0.yaml", "--format", "kml", "-o", "{out}"], "argument --format: invalid choice"),
    (["export", PLANS / "uav0.yaml", "--format", "geojson", "-o", "{out}", "--origin", "91,0"], "--origin"),
    (["import", "{out}", "-o", "{out}/x.txt"], "-o: expected a .yaml, .yml or .json file"),
    (["demo", "--status-every", "0"], "argument --status-every"),
]


@pytest.mark.parametrize("argv,fragment", BAD_OPTIONS, ids=[" ".join(map(str, a[0][:1] + a[0][2:]))[:60] for a in BAD_OPTIONS])
def test_bad_option_is_one_line_exit_2(tmp_path, capsys, argv, fragment):
    out_dir = tmp_path / "out"
    argv = [str(a).replace("{out}", str(out_dir)) for a in argv]
    with warnings.catch_warnings():
        warnings.simplefilter("error")  # `--tau inf` printed a numpy RuntimeWarning first
        rc, out, err = run(argv, capsys)
    assert rc == 2 and out == ""
    line = one_line(err)
    assert fragment in line, line
    assert not out_dir.exists()


def test_connect_urls_users_write_are_accepted():
    for url in ("udpin://0.0.0.0:14540", "udpout://192.168.1.12:14550", "tcpout://[::1]:5760", "udp://:14540",
                "serial:///dev/ttyACM0:57600"):
        cli.check_connect_url(url)


def test_a_plan_too_long_to_fly_is_refused_before_connecting(tmp_path, capsys):
    f = tmp_path / "long.yaml"
    f.write_text("id: long\nmax_speed: 5\nwaypoints: [[0, 0, 10, 0], [100, 0, 10, 1.0e+7]]\n")
    for argv in (["track", f], ["fly", f, "--connect", "udpin://127.0.0.1:9"]):
        t0 = time.monotonic()
        rc, out, err = run(argv, capsys)
        line = one_line(err)
        assert rc == 2 and out == "" and time.monotonic() - t0 < 5
        assert str(f) in line and "plan long" in line and "2e+08 follower steps" in line and "MAX_FLIGHT_STEPS" in line
    f.write_text("id: far\nmax_speed: 5\nwaypoints: [[0, 0, 10, 0], [1.0e+6, 0, 10, 2.0e+5]]\n")
    rc, _, err = run(["track", f], capsys)
    assert rc == 2 and "1e+07 reference points" in one_line(err) and "MAX_DENSE_POINTS" in err


# ---------------------------------------------------------------------------------------------
# broken pipes, exit codes, modes, ignored files


def _many_conflicts(tmp_path: Path) -> Path:
    f = tmp_path / "many.yaml"
    f.write_text(yaml.safe_dump({"plans": [
        {"id": f"d{i}", "max_speed": 20, "waypoints": [[0, float(i), 10, 0], [1000, float(i), 10, 100]]}
        for i in range(60)]}))
    return f


@pytest.mark.parametrize("extra", [["--json"], []], ids=["json", "table"])
def test_broken_pipe_is_quiet(tmp_path, extra):
    """`utm4d detect ... | head -c 10`: no traceback, no 'Exception ignored', exit 141 (SIGPIPE's)."""
    proc = subprocess.Popen([sys.executable, "-m", "utm4d.cli", "detect", str(_many_conflicts(tmp_path)),
                             "--delta", "50", *extra], cwd=ROOT, env=ENV, stdout=subprocess.PIPE,
                            stderr=subprocess.PIPE)
    head = proc.stdout.read(10)
    proc.stdout.close()  # the reader goes away
    err = proc.stderr.read().decode()
    assert proc.wait(timeout=60) == cli.EXIT_BROKEN_PIPE
    assert len(head) == 10 and err == ""


def test_detect_exits_0_with_conflicts_resolve_1_when_some_are_left(tmp_path, capsys):
    pair = [PLANS / "uav0.yaml", PLANS / "uav1.yaml", "--delta", "10", "--tau", "5"]
    rc, out, _ = run(["detect", *pair], capsys)
    assert rc == 0 and "1 loss of separation between 1 plan pair; 2 plans" in out
    rc, out, _ = run(["detect", *pair, "--mode", "waypoint"], capsys)
    assert rc == 0 and "1 conflicting waypoint pair (the paper's waypoint rule" in out
    # the paper's time-shift baseline leaves a loss between the samples: exit 1, plans written all the same
    rc, out, _ = run(["resolve", *pair, "--method", "timeshift", "-o", tmp_path / "ts"], capsys)
    assert rc == 1 and "1 loss of separation" in out and len(list((tmp_path / "ts").iterdir())) == 2


SINGULAR_AS_PLURAL = re.compile(r"\b1 (iterations|rounds|plans|drones|pairs|plan pairs|waypoints|losses|files|"
                                r"conflicting waypoint pairs|revisions|events)\b")


def test_grammar_of_the_summaries(tmp_path, capsys):
    outputs = []
    for argv in (["resolve", PLANS / "uav0.yaml", PLANS / "uav1.yaml", "--delta", "10", "--tau", "5", "-o", tmp_path / "r"],
                 ["detect", PLANS / "uav0.yaml", PLANS / "uav1.yaml", "--delta", "10", "--tau", "5"],
                 ["detect", PLANS / "uav0.yaml", PLANS / "uav1.yaml", "--delta", "10", "--tau", "5", "--mode", "waypoint"],
                 ["detect", PLANS / "single.yaml"],
                 ["export", PLANS / "uav0.yaml", "--format", "qgc", "-o", tmp_path / "u.plan"]):
        rc, out, err = run(argv, capsys)
        assert rc == 0, err
        outputs.append(out + err)
    text = "\n".join(outputs)
    assert "2 plans, 1 loss of separation" in text and "wrote 1 file (qgc, 1 plan)" in text
    assert "0 losses of separation between 0 plan pairs; 1 plan, " in text
    assert not SINGULAR_AS_PLURAL.search(text), SINGULAR_AS_PLURAL.search(text)


def test_files_written_honour_the_umask(tmp_path, capsys):
    old = os.umask(0o027)
    try:
        assert run(["resolve", PLANS / "scenario_crossing.yaml", "-o", tmp_path / "r"], capsys)[0] == 0
        assert run(["track", PLANS / "single.yaml", "--log", tmp_path / "t.csv"], capsys)[0] == 0
        assert run(["export", PLANS / "uav0.yaml", "--format", "qgc", "-o", tmp_path / "u.plan"], capsys)[0] == 0
        assert run(["import", tmp_path / "u.plan", "-o", tmp_path / "u.yaml"], capsys)[0] == 0
        assert run(["export", PLANS / "uav0.yaml", "--format", "geojson", "-o", tmp_path / "u.geojson"], capsys)[0] == 0
    finally:
        os.umask(old)
    files = [*(tmp_path / "r").iterdir(), tmp_path / "t.csv", tmp_path / "u.plan", tmp_path / "u.yaml",
             tmp_path / "u.geojson"]
    assert len(files) == 9
    for f in files:
        assert stat.S_IMODE(f.stat().st_mode) == 0o640, (f, oct(f.stat().st_mode))
    assert not [p for p in tmp_path.rglob(".*.tmp")]  # no staging files left


def test_hub_files_in_the_working_directory_are_git_ignored():
    if shutil.which("git") is None or not (ROOT / ".git").exists():
        pytest.skip("not a git checkout")
    names = ["tokens.yaml", "utm4d-tokens.yaml", "utm4d-hub.sqlite", "utm4d-hub.sqlite-wal", "utm4d-hub.sqlite-shm"]
    r = subprocess.run(["git", "check-ignore", *names], cwd=ROOT, capture_output=True, text=True)
    assert r.stdout.split() == names


# ---------------------------------------------------------------------------------------------
# --help: defaults and argument descriptions everywhere


def _subparsers():
    parser = build_parser()
    action = next(a for a in parser._actions if a.__class__.__name__ == "_SubParsersAction")
    return action.choices


def test_help_shows_every_default_and_describes_every_argument():
    import argparse

    for name, sub in _subparsers().items():
        for a in sub._actions:
            if isinstance(a, argparse._HelpAction):
                continue
            assert a.help, f"utm4d {name} {a.dest}: no help text"
            if not a.option_strings:
                continue  # positional: described above
            if a.default not in (None, False) and a.required is False:
                assert "default" in a.help, f"utm4d {name} {a.option_strings[0]}: default {a.default!r} not shown"


def test_help_lists_the_choices_defaults(capsys):
    for argv, words in ((["detect", "--help"], ["continuous (default)", "PLANS", "one airspace"]),
                        (["resolve", "--help"], ["(default joint", "geometric (default)", "(default 200 continuous"]),
                        (["bench", "--help"], ["(default uavs", "--quick"]),
                        (["track", "--help"], ["one plan file"]),
                        (["--help"], ["Exit codes", "import", "export"])):
        rc, out, _ = run(argv, capsys)
        text = " ".join(out.split())
        assert rc == 0
        for w in words:
            assert w in text, (argv, w)


# ---------------------------------------------------------------------------------------------
# the README's own examples run as written


def _readme_commands(section: str) -> list[tuple[list[str], str]]:
    text = (ROOT / "README.md").read_text()
    start = text.index(section)
    block = text[start:].split("```sh", 1)[1].split("```", 1)[0]
    cmds = []
    for line in block.splitlines():
        line, _, comment = line.partition("#")
        line = line.strip().removeprefix(".venv/bin/")
        if line.startswith("utm4d "):
            cmds.append((shlex.split(line)[1:], comment))
    return cmds


OFFLINE = {"detect", "resolve", "track", "import", "export"}


@pytest.mark.parametrize("section,expected", [("## The commands", OFFLINE | {"generate"}),
                                              ("## The first five minutes", OFFLINE | {"bench"})])
def test_readme_command_examples_run(tmp_path, capsys, monkeypatch, section, expected):
    """The README's examples as a new user types them (the demo lines are the slow tests' job)."""
    shutil.copytree(PLANS, tmp_path / "flightplans")
    monkeypatch.chdir(tmp_path)
    cmds = [c for c in _readme_commands(section) if c[0][0] in expected]
    assert {c[0][0] for c in cmds} == expected, cmds
    for argv, comment in cmds:
        rc, out, err = run(argv, capsys)
        assert rc == (1 if "exit 1" in comment else 0), (argv, rc, err)  # the README says which exit 1
        # an error line or log record, not the word in a progress line ("errors: 84.8/85 s", shown
        # when the command runs long, as on a loaded machine)
        assert not re.search(r"\berror\b", err, re.IGNORECASE), (argv, err)


# ---------------------------------------------------------------------------------------------
# progress


class FakeClock:
    def __init__(self):
        self.t = 0.0

    def __call__(self):
        return self.t


def test_status_line_plain_and_live():
    clock = FakeClock()
    buf = io.StringIO()
    line = progress.StatusLine(buf, every=5.0, tty=False, clock=clock)
    assert line.update("a") and not line.update("b")  # within 5 s: nothing
    clock.t = 5.1
    assert line.update("c")
    line.message("event")
    assert buf.getvalue() == "a\nc\nevent\n"
    live = io.StringIO()
    line = progress.StatusLine(live, refresh=0.5, tty=True, clock=clock)
    line.update("first")
    line.message("event")
    clock.t += 1
    line.update("second")
    line.close()
    assert live.getvalue() == ("\rfirst\x1b[K" "\r\x1b[Kevent\nfirst\x1b[K" "\rsecond\x1b[K" "\r\x1b[K")


def test_status_line_survives_a_closed_stream():
    class Closed(io.StringIO):
        def write(self, s):
            raise BrokenPipeError(32, "Broken pipe")

    line = progress.StatusLine(Closed(), tty=False)
    line.update("x")
    line.message("y")  # no exception: progress never ends a flight
    assert line.closed


class Sample:
    def __init__(self, pid, t, pos, te, epoch=1000.0):
        self.plan_id, self.t, self.position, self.time_error, self.epoch = pid, t, np.array(pos, float), te, epoch


def test_fleet_status_phases_time_error_and_nearest_drone():
    fleet = progress.FleetStatus()
    fleet.add("uav0", 37.5, 1000.0)
    fleet.add("uav1", 37.5, 1000.0)
    assert fleet.text(now=990.0).startswith("[t= -10.00 s] uav0 connecting")
    fleet.event("uav0", "armed")
    fleet.event("uav0", "at the first waypoint; plan uav0 starts in 3.0 s")
    assert "uav0 waiting for start" in fleet.text(now=997.0)
    fleet.sample(Sample("uav0", 12.0, [40, 0, 10], -0.04))
    fleet.sample(Sample("uav1", 12.0, [40, -9, 10], 0.02))
    text = fleet.text(now=1012.0)
    assert text.startswith("[t= +12.00 s]")
    assert "uav0 following time err -0.04 s nearest uav1 9.0 m" in text
    assert "uav1 following time err +0.02 s nearest uav0 9.0 m" in text
    fleet.event("uav0", "plan revised: 8 waypoints, ends at 45 s")
    assert "rev 1" in fleet.text(now=1013.0)
    # a revision's own end (not the plan as filed: the PX4 ring showed a drone 'holding at the end' 36 s
    # before its revised end)
    assert "uav0 following" in fleet.text(now=1040.0) and "uav0 holding" not in fleet.text(now=1040.0)
    assert "uav0 holding at the end" in fleet.text(now=1046.0)  # past its last waypoint: no time error
    fleet.event("uav0", "hold; landing")
    t = fleet.text(now=1041.0)
    assert "uav0 landing 0 s" in t and "nearest" not in t.split("|")[0]
    fleet.event("uav0", "landed and disarmed")
    fleet.event("uav1", "landed and disarmed")
    assert fleet.text(now=1050.0) is None  # all down: the line goes quiet


def test_bar_prints_plain_lines_off_a_terminal():
    buf = io.StringIO()
    with progress.Bar(100, "track x: flying", "s", stream=buf, tty=False, every=0.05) as b:
        for k in range(5):
            b.set(20 * (k + 1))
            time.sleep(0.06)
    assert b.lines and re.match(r"track x: flying: \d+/100 s \(\d+ %\), \d+ s elapsed", b.lines[0])
    assert buf.getvalue().splitlines() == b.lines


def test_track_shows_progress_on_long_inputs(capsys, monkeypatch):
    monkeypatch.setattr(cli, "TRACK_PROGRESS_DELAY", 0.0)
    monkeypatch.setattr(progress, "BAR_EVERY", 0.05)
    rc, out, err = run(["track", PLANS / "single.yaml"], capsys)
    assert rc == 0 and "finish time" in out
    assert re.search(r"track single: (reference curve|flying|errors): [\d.]+/42 s", err), err


def test_track_is_quiet_on_short_inputs(capsys):
    rc, _, err = run(["track", PLANS / "single.yaml"], capsys)
    assert rc == 0 and err == ""


def test_demo_status_line_and_serve_prints_the_summary_before_holding(monkeypatch, capsys):
    """The CLI wiring on a synthetic run: the status line (phase, plan time, time error, nearest
    drone) every --status-every s; with --serve the table comes before the hub holds."""
    from test_inflight import synthetic_result

    async def fake_run_demo(config, on_event=None, stop=None, drones_in_process=None, serve=None):
        fleet = config.status
        epoch = time.time()
        for pid in ("uav0", "uav1"):
            fleet.add(pid, 37.5, epoch)
        fleet.sample(Sample("uav0", 1.0, [0, 0, 10], -0.03, epoch))
        fleet.sample(Sample("uav1", 1.0, [30, 40, 10], 0.01, epoch))
        on_event(demo.DemoEvent(0.5, "info", None, "an event"))
        await asyncio.sleep(0.7)
        result = synthetic_result(config.scenario)
        if serve is not None:
            holding = asyncio.create_task(serve("http://127.0.0.1:1", result))
            await asyncio.sleep(0.2)
            holding.cancel()  # stands in for Ctrl-C
            with pytest.raises(asyncio.CancelledError):
                await holding
        return result

    monkeypatch.setattr(demo, "run_demo", fake_run_demo)
    # the synthetic run's uav0 and uav2 come 4 m apart: a flown loss, where scenario 1's hub was to
    # keep them apart, fails the run and says so (scenario 3 shows one on purpose: exit 0)
    assert main(["demo", "--scenario", "1", "--status-every", "0.2", "--serve"]) == 1
    out, err = capsys.readouterr()
    assert "utm4d demo: flown loss of separation: uav0-uav2 4.00 m < delta 10 m at t=5.0 s" in err
    assert main(["demo", "--scenario", "3", "--status-every", "0.2"]) == 0
    assert "flown loss" not in capsys.readouterr().err
    assert "[t=  +0.50 s] an event" in out
    assert re.search(r"\[t= *\+\d+\.\d+ s\] uav0 following time err -0.03 s nearest uav1 50.0 m \| uav1 following", out), out
    table = out.index("pair ")
    assert table < out.index("run over") and out.count("pair ") == 1  # summary first, printed once


def _free_udp_port() -> int:
    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


@pytest.mark.slow
def test_fly_prints_a_status_line_through_the_whole_flight(tmp_path):
    """`utm4d fly` against the mock: status lines while waiting for the start (negative plan time),
    following (plan time, time error) and landing: no long silence."""
    plan_file = tmp_path / "short.yaml"
    plan_file.write_text("id: short\nmax_speed: 4.0\norigin: {lat: 37.41, lon: -6.0, alt: 0.0}\n"
                         "waypoints:\n  - {x: 0, y: 0, z: 4, t: 0}\n  - {x: 12, y: 5, z: 5, t: 6}\n")
    port = _free_udp_port()
    sim = subprocess.Popen([sys.executable, "-m", "utm4d.cli", "sim", str(plan_file), "--base-port", str(port),
                            "--armable-after", "0", *quick_sim_args()], cwd=ROOT, env=ENV, stdout=subprocess.DEVNULL,
                           stderr=subprocess.DEVNULL)
    try:
        fly = subprocess.run([sys.executable, "-m", "utm4d.cli", "fly", str(plan_file), "--connect",
                              f"udpin://127.0.0.1:{port}", "--start-at", "+15", "--status-every", "1", "--json"],
                             cwd=ROOT, env=ENV, capture_output=True, text=True, timeout=120)
    finally:
        sim.send_signal(signal.SIGINT)
        try:
            sim.wait(timeout=10)
        except subprocess.TimeoutExpired:
            sim.kill()
            sim.wait()
    assert fly.returncode == 0, fly.stderr
    assert json.loads(fly.stdout)["status"] == "completed"
    status = [ln for ln in fly.stderr.splitlines() if ln.startswith("short ")]
    assert any(re.match(r"short (climbing|to first waypoint|waiting for start) \d+ s t=-\d+\.\d/6\.0 s", s)
               for s in status), status
    assert any(re.match(r"short following t=\+\d\.\d/6\.0 s time err [-+]\d\.\d\d s", s) for s in status), status
    assert any(s.startswith("short landing ") for s in status), status
    assert len(status) >= 15, fly.stderr  # one a second from connecting to landed: no long silence
