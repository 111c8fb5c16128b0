"""The `rlps` command's errors and flags: the real command in a subprocess.

A bad flag, value, file or environment id prints one line `rlps <cmd>: error: ...`
and exits 2; an unreachable server exits 1; `--debug` shows the traceback.
"""

from __future__ import annotations

import os
import socket
import subprocess
import sys
import time
from pathlib import Path

import pytest

from rlps.cli import flags


def rlps(*args: str, env: dict[str, str] | None = None, cwd: Path | None = None,
         timeout: float = 120) -> subprocess.CompletedProcess:
    base = {k: v for k, v in os.environ.items() if not k.startswith("RLPS_")}
    return subprocess.run([sys.executable, "-m", "rlps.cli", *args], capture_output=True, text=True,
                          timeout=timeout, env={**base, **(env or {})}, cwd=cwd)


def error_line(out: subprocess.CompletedProcess, cmd: str, status: int) -> str:
    """The one stderr line of a failed command (asserting status, one line, no traceback)."""
    assert out.returncode == status, out.stdout + out.stderr
    assert "Traceback" not in out.stderr, out.stderr
    lines = out.stderr.strip().splitlines()
    assert len(lines) == 1, out.stderr
    assert lines[0].startswith(f"rlps {cmd}: error: "), lines[0]
    return lines[0]


# --------------------------------------------------------------------------- usage errors: exit 2


def test_worker_unknown_env():
    line = error_line(rlps("worker", "--env", "Nope-v0"), "worker", 2)
    assert "--env Nope-v0: Environment `Nope` doesn't exist" in line


def test_worker_env_kwargs_not_json():
    line = error_line(rlps("worker", "--env-kwargs", "{bad json"), "worker", 2)
    assert "--env-kwargs '{bad json' is not valid JSON" in line and "JSON object" in line


def test_worker_env_kwargs_the_env_refuses():
    line = error_line(rlps("worker", "--env-kwargs", '{"bogus": 1}'), "worker", 2)
    assert "--env CartPole-v1 with --env-kwargs" in line and "bogus" in line


def test_server_workers_zero():
    line = error_line(rlps("server", "--workers", "0"), "server", 2)
    assert "--workers: must be at least 1, got 0" in line


def test_server_settings_validation_is_a_usage_error():
    """A ValueError of the settings (not of argparse) maps to the same one line."""
    line = error_line(rlps("server", "--workers", "2", "--min-workers", "3"), "server", 2)
    assert "--min-workers (3) cannot be more than --workers (2)" in line


def test_server_bad_port_and_bad_choice():
    assert "--port: must be a port number 0..65535, got 70000" in error_line(
        rlps("server", "--port", "70000"), "server", 2)
    assert "--aggregator: invalid choice: 'nope'" in error_line(
        rlps("server", "--aggregator", "nope"), "server", 2)


def test_bad_environment_variable_names_the_variable():
    line = error_line(rlps("server", env={"RLPS_WORKERS": "abc"}), "server", 2)
    assert "RLPS_WORKERS='abc': --workers expected an integer, got 'abc'" in line


def test_train_unknown_env_fails_before_starting_anything(tmp_path):
    run_dir = tmp_path / "run"
    t0 = time.monotonic()
    line = error_line(rlps("train", "--env", "Nope-v0", "--run-dir", str(run_dir), cwd=tmp_path), "train", 2)
    assert "--env Nope-v0: Environment `Nope` doesn't exist" in line
    assert not run_dir.exists() and not (tmp_path / "runs").exists()  # no run folder, no server, no worker
    assert time.monotonic() - t0 < 60


@pytest.mark.parametrize("name,text,expected", [
    ("missing.toml", None, "missing.toml: cannot read the config file"),
    ("bad.toml", "workers = [1\n", "bad.toml: not valid TOML"),
    ("bad.yaml", "workers: [1\n  x: 2\n", "bad.yaml: not valid YAML"),
    ("run.ini", "workers=2\n", "run.ini: config files are .toml, .yaml/.yml or .json"),
    ("unknown.toml", 'workers = 2\nfoo = 1\nbar-baz = "x"\n', "unknown.toml: unknown settings bar-baz, foo"),
    ("wrong.json", '{"workers": "two"}', "wrong.json: workers: --workers expected an integer, got 'two'"),
    ("list.json", "[1, 2]", "list.json: expected a mapping of names to values"),
])
def test_train_bad_config_file(tmp_path, name, text, expected):
    path = tmp_path / name
    if text is not None:
        path.write_text(text)
    line = error_line(rlps("train", "--config", str(path), cwd=tmp_path), "train", 2)
    assert expected in line


def test_unknown_flag_and_command():
    assert "unrecognized arguments: --frob" in error_line(rlps("server", "--frob"), "server", 2)
    out = rlps("frob")
    assert out.returncode == 2 and out.stderr.strip().startswith("rlps: error: argument COMMAND: invalid choice")
    assert len(out.stderr.strip().splitlines()) == 1


# --------------------------------------------------------------------------- runtime failures: exit 1


def test_worker_unreachable_server_fails_in_seconds():
    """The first join waits at most --connect-timeout (10 s by default), not the client's
    full retry schedule."""
    t0 = time.monotonic()
    line = error_line(rlps("worker", "--server", "127.0.0.1:1"), "worker", 1)
    assert time.monotonic() - t0 < 40
    assert "cannot reach the server at 127.0.0.1:1" in line and "--server" in line


def test_worker_reads_the_server_address_from_standard_input(make_server):
    """`--server -`: the first line of stdin is the address (rlps train starts its workers
    before its server); the worker joins and trains."""
    server = make_server(workers=1, aggregator="avg")
    out = subprocess.run([sys.executable, "-m", "rlps.cli", "worker", "--server", "-", "--max-rounds", "3",
                          "--min-steps", "64", "--min-episodes", "1", "--epochs", "3"],
                         input=server.address + "\n", capture_output=True, text=True, timeout=120)
    assert out.returncode == 0, out.stdout + out.stderr
    assert server.core.version == 3


@pytest.mark.parametrize("stdin,status,expected", [
    ("", 1, "--server -: standard input closed before a server address came"),
    ("nowhere\n", 2, "--server 'nowhere' must be HOST:PORT"),
])
def test_worker_without_an_address_on_standard_input(stdin, status, expected):
    out = subprocess.run([sys.executable, "-m", "rlps.cli", "worker", "--server", "-"], input=stdin,
                         capture_output=True, text=True, timeout=120)
    assert expected in error_line(out, "worker", status)


def test_status_unreachable_server():
    t0 = time.monotonic()
    line = error_line(rlps("status", "--server", "127.0.0.1:1"), "status", 1)
    assert time.monotonic() - t0 < 30
    assert "cannot reach the server at 127.0.0.1:1" in line


# --------------------------------------------------------------------------- --debug


@pytest.mark.parametrize("argv", [["--debug", "server", "--workers", "0"], ["server", "--workers", "0", "--debug"]])
def test_debug_shows_the_traceback(argv):
    out = rlps(*argv)
    assert out.returncode == 2
    assert "Traceback (most recent call last)" in out.stderr and "UsageError" in out.stderr


def test_debug_shows_the_traceback_of_an_unreachable_server():
    out = rlps("status", "--server", "127.0.0.1:1", "--debug")
    assert out.returncode == 1 and "Traceback" in out.stderr and "rlps.errors.Unavailable: UNAVAILABLE" in out.stderr


# --------------------------------------------------------------------------- one source of flags


def test_flags_module_imports_no_gymnasium_torch_or_matplotlib():
    code = ("import sys, rlps.cli, rlps.cli.flags, rlps.cli.health, rlps.cli.status, rlps.server.cli; "
            "print(sorted(m for m in ('gymnasium', 'torch', 'matplotlib') if m in sys.modules))")
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=120)
    assert out.returncode == 0, out.stderr
    assert out.stdout.strip() == "[]", out.stdout


@pytest.mark.parametrize("cmd", ["train", "worker", "server"])
def test_flags_and_checks_import_no_torch(cmd):
    """Building a command's flags and checking them stays free of torch, so that `rlps train`
    starts its workers (whose imports take seconds) before it imports the server."""
    code = ("import sys\n"
            "from rlps.cli import build_parser\n"
            f"argv = [{cmd!r}, '--env', 'CartPole-v1'] if {cmd!r} != 'server' else ['server']\n"
            "parser, mod = build_parser(argv, argv[0])\n"
            "mod.check(parser.parse_args(argv))\n"
            "print('torch' in sys.modules)\n")
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=120)
    assert out.returncode == 0, out.stderr
    assert out.stdout.strip() == "False"


def parse(cmd: str, *argv: str):
    from rlps.cli import build_parser

    parser, _ = build_parser([cmd, *argv], cmd)
    return parser.parse_args([cmd, *argv])


def test_train_shares_the_server_flags_with_its_own_defaults(monkeypatch):
    for k in [k for k in os.environ if k.startswith("RLPS_")]:
        monkeypatch.delenv(k)
    server, train = parse("server"), parse("train")
    assert (server.port, server.metrics_port, server.checkpoint_interval) == (50051, 9100, 10)
    assert (train.port, train.metrics_port, train.checkpoint_interval) == (0, 0, 50)
    for dest, default in flags.TRAIN_DEFAULTS.items():
        assert getattr(train, dest) == default
    # the barrier flags are the same definitions with the same defaults, under the paper's preset
    # (the tuned one, train's default, sets the server's --lr)
    paper = parse("train", "--preset", "paper")
    for f in flags.BARRIER.flags:
        assert getattr(paper, f.dest) == getattr(server, f.dest), f.flag
    assert train.lr != server.lr
    # the environment still wins over train's own default
    monkeypatch.setenv("RLPS_PORT", "6000")
    assert parse("train").port == 6000


def test_tensorboard_flags(tmp_path):
    from rlps.cli.train import Run
    from rlps.server.cli import config_from

    assert config_from(parse("server")).tensorboard is None
    assert config_from(parse("server", "--tensorboard", str(tmp_path))).tensorboard == str(tmp_path)
    assert config_from(parse("server", "--no-tensorboard")).tensorboard is None
    run = tmp_path / "run"
    assert Run(parse("train", "--run-dir", str(run))).tensorboard == str(run / "tb")
    assert Run(parse("train", "--run-dir", str(run), "--no-tensorboard")).tensorboard is None
    assert Run(parse("train", "--run-dir", str(run), "--tensorboard", "")).tensorboard is None
    assert Run(parse("train", "--run-dir", str(run), "--tensorboard", str(tmp_path / "tb2"))).tensorboard == \
        str(tmp_path / "tb2")


def test_train_config_values_sit_under_the_command_line(tmp_path):
    cfg = tmp_path / "run.yaml"
    cfg.write_text("workers: 3\nmax-rounds: 7\nenv_kwargs: {continuous: false}\nnorm-adv: false\n")
    args = parse("train", "--config", str(cfg), "--workers", "2")
    assert (args.workers, args.max_rounds, args.norm_adv) == (2, 7, False)
    assert args.env_kwargs == '{"continuous": false}'


def test_every_flag_has_help_and_one_env_variable():
    for cmd in ("server", "worker", "train", "status", "health"):
        from rlps.cli import build_parser, command_actions

        parser, _ = build_parser([cmd], cmd)
        for a in command_actions(parser, cmd):
            assert a.help, (cmd, a.option_strings)
            if a.option_strings[0] not in ("-h", "--debug") and not a.option_strings[0].startswith("--no-"):
                assert "[env RLPS_" in a.help, (cmd, a.option_strings)


def test_train_whose_server_cannot_start_stops_its_workers(tmp_path):
    """The workers start before the server; when the server cannot bind its port the run
    fails with one line and stops its worker."""
    with socket.socket() as taken:
        taken.bind(("127.0.0.1", 0))
        taken.listen()
        port = taken.getsockname()[1]
        run_dir = tmp_path / "run"
        out = rlps("train", "--port", str(port), "--run-dir", str(run_dir), "--no-progress", "--seed", "918273",
                   cwd=tmp_path)
    assert out.returncode == 1 and "Traceback" not in out.stderr, out.stderr
    # gRPC's own log line about the bind may come first
    assert out.stderr.strip().splitlines()[-1] == (
        f"rlps train: error: the server did not start: could not bind 127.0.0.1:{port}"), out.stderr
    assert (run_dir / "worker-0.log").exists()  # it was started ...
    left = []  # ... and is gone: no process of this run's worker command line is left
    for cmdline in Path("/proc").glob("[0-9]*/cmdline"):
        try:
            argv = cmdline.read_bytes().split(b"\0")
        except OSError:
            continue
        if b"worker" in argv and b"918273" in argv:
            left.append(cmdline.parent.name)
    assert not left, left


def test_rule_options_become_server_flags_and_settings():
    """Each rule's declared options (server/rules.py) are `rlps server` flags with their declared
    default, help and check, and reach Settings.rule_options."""
    from rlps.cli import build_parser, command_actions
    from rlps.server.cli import settings_from
    from rlps.server.rules import rule_options

    declared = rule_options()
    assert {"trim_fraction", "krum_f", "krum_m"} <= set(declared)
    parser, _ = build_parser(["server"], "server")
    flags = {a.option_strings[0]: a for a in command_actions(parser, "server") if a.option_strings}
    for o in declared.values():
        assert flags[o.flag].default == o.default and o.help in flags[o.flag].help
    args = parser.parse_args(["server", "--aggregator", "krum", "--workers", "3", "--krum-f", "0"])
    assert settings_from(args).rule_options == {**{n: o.default for n, o in declared.items()}, "krum_f": 0}
    out = rlps("server", "--trim-fraction", "0.7")
    assert out.returncode == 2 and "--trim-fraction: must be in [0, 0.5), got 0.7" in out.stderr


def test_the_flag_and_metric_reference_is_current():
    """docs/reference.md is generated from the parsers and the metrics' registries (make docs)."""
    from rlps.cli.reference import generate

    committed = (Path(__file__).resolve().parents[1] / "docs" / "reference.md").read_text()
    assert generate() == committed, "docs/reference.md is stale: run make docs"
