"""The two command lines as a newcomer meets them: help that ends with a real example, and
config files whose misspelled tables are refused instead of ignored (issue 20)."""

from __future__ import annotations

import argparse
import shlex
from pathlib import Path

import pytest

from finger_edge import cli as edge_cli
from protocol.cli import _subparsers
from protocol.settings import ConfigError, check_tables
from workstation import cli as ws_cli


def _commands() -> list[tuple[str, list[str], argparse.ArgumentParser]]:
    """(program, argv prefix, parser) for every command and sub-action of both programs."""
    out = []
    for prog, build in (("tfm-workstation", ws_cli.build_parser), ("finger-edge", edge_cli.build_parser)):
        for name, parser in _subparsers(build()).items():
            children = _subparsers(parser)
            if children:
                out += [(prog, [name, action], child) for action, child in children.items()]
            else:
                out.append((prog, [name], parser))
    return out


COMMANDS = _commands()
IDS = [" ".join([p, *a]) for p, a, _ in COMMANDS]


@pytest.mark.parametrize(("prog", "argv", "parser"), COMMANDS, ids=IDS)
def test_help_ends_with_an_example_that_parses(prog: str, argv: list[str],
                                               parser: argparse.ArgumentParser) -> None:
    text = parser.format_help().rstrip()
    assert "``" not in text and ":mod:" not in text, "reStructuredText markup in --help"
    head, _, example = text.rpartition("\nexample:\n")
    assert head, f"{prog} {' '.join(argv)} --help does not end with an example"
    words = shlex.split(example.strip())
    assert words[0] == prog and words[1:1 + len(argv)] == argv, example
    root = ws_cli.build_parser() if prog == "tfm-workstation" else edge_cli.build_parser()
    root.parse_args(words[1:])  # a SystemExit here is an example with a flag that does not exist


def _config_commands() -> list[tuple[str, list[str], argparse.ArgumentParser]]:
    return [(p, a, c) for p, a, c in COMMANDS if any("--config" in act.option_strings for act in c._actions)]


def test_every_command_with_a_config_names_its_tables() -> None:
    found = _config_commands()
    assert len(found) >= 8  # run, record, bridge, demo, experiment, sim info/push, finger-edge run/status
    for prog, argv, parser in found:
        tables = parser._defaults.get("config_tables")
        assert tables, f"{prog} {' '.join(argv)} takes --config but names no tables it reads"


REQUIRED = {("tfm-workstation", "record"): ["--out", "{tmp}/data"],
            ("tfm-workstation", "calibrate"): ["--out", "{tmp}/data"],
            ("tfm-workstation", "sim render-examples"): ["--out", "{tmp}/data"]}


@pytest.mark.parametrize(("prog", "argv", "parser"), _config_commands(),
                         ids=[" ".join([p, *a]) for p, a, _ in _config_commands()])
def test_a_misspelled_table_is_refused_before_anything_starts(
        prog: str, argv: list[str], parser: argparse.ArgumentParser, tmp_path: Path,
        capsys: pytest.CaptureFixture[str]) -> None:
    known = sorted(parser._defaults["config_tables"])
    wrong = known[0][:-1] + known[0][-1] * 2  # [zenohh], [controllerr]: one letter off
    bad = tmp_path / "bad.toml"
    bad.write_text(f"[{wrong}]\nkind = 'open-loop'\n")
    extra = [a.format(tmp=tmp_path) for a in REQUIRED.get((prog, " ".join(argv)), [])]
    main = ws_cli.main if prog == "tfm-workstation" else edge_cli.main
    rc = main([*argv, *extra, "--config", str(bad)])
    err = capsys.readouterr().err
    assert rc == 2
    assert f"unknown table [{wrong}]" in err and f"did you mean [{known[0]}]?" in err, err
    assert not (tmp_path / "data").exists(), "the command started before refusing its config"


def test_check_tables_accepts_known_tables_and_names_a_stray_key(tmp_path: Path) -> None:
    good = tmp_path / "good.toml"
    good.write_text("[controller]\nkind = 'pd'\n[zenoh]\nmode = 'peer'\n")
    check_tables(good, ("controller", "zenoh"))
    stray = tmp_path / "stray.toml"
    stray.write_text("kind = 'pd'\n")
    with pytest.raises(ConfigError, match=r"unknown top-level key \[kind\]"):
        check_tables(stray, ("controller",))


def test_a_run_that_never_saw_contact_or_fell_behind_says_so(caplog: pytest.LogCaptureFixture) -> None:
    import logging

    from workstation.commands.run import _warn_if_invalid
    from workstation.live.runner import LiveStats

    fine = LiveStats(steps=200, contact_steps=80, skipped=10)
    blind = LiveStats(steps=200, contact_steps=0, skipped=0)
    behind = LiveStats(steps=100, contact_steps=50, skipped=300)
    with caplog.at_level(logging.WARNING):
        _warn_if_invalid("pd", fine)
        assert not caplog.records
        _warn_if_invalid("open-loop", blind)  # open loop never looks for contact
        assert not caplog.records
        _warn_if_invalid("pd", blind)
        _warn_if_invalid("dfpc", behind)
    text = "\n".join(r.getMessage() for r in caplog.records)
    assert "pd never detected contact in 200 steps" in text
    assert "fell behind: 300 of 400 frames skipped" in text


def test_the_demo_flags_a_push_the_controller_did_not_really_run() -> None:
    from workstation.demo.demo import PushRecord

    ok = PushRecord("pd", 2, 1, compute_ms=[1.0] * 100, contact_steps=60, skipped=(4, 10))
    assert ok.doubts() == []
    blind = PushRecord("pd", 2, 1, compute_ms=[1.0] * 100, contact_steps=0, skipped=(0, 0))
    [doubt] = blind.doubts()
    assert doubt.startswith("the controller never detected contact") and "on_score" in doubt
    assert PushRecord("open-loop", 2, 1, compute_ms=[0.1] * 100).doubts() == []
    behind = PushRecord("dfpc", 1, 1, compute_ms=[90.0] * 20, contact_steps=15, skipped=(5, 105))
    assert behind.doubts() == ["the controller fell behind (100 frames skipped)"]


def _alone(port: int) -> list[str]:
    """A Zenoh session listening on its own free loopback port: nothing else is there."""
    return ["--listen", f"tcp/127.0.0.1:{port}", "--connect", f"tcp/127.0.0.1:{port}"]


def test_run_with_nothing_to_control_says_so_and_exits_3(tmp_path: Path, caplog: pytest.LogCaptureFixture,
                                                         capsys: pytest.CaptureFixture[str]) -> None:
    import logging

    from tests.conftest import free_port

    with caplog.at_level(logging.WARNING):
        rc = ws_cli.main(["run", "--controller", "open-loop", "--model", str(tmp_path / "no-model"),
                          "--duration-s", "6", *_alone(free_port())])
    assert rc == 3
    assert "no frame arrived on tfm/finger/finger0/frame" in capsys.readouterr().err
    said = [m for m in (r.getMessage() for r in caplog.records)
            if "no frame on tfm/finger/finger0/frame for" in m]
    assert said and "finger finger0 not seen" in said[0]  # said while it ran, not only at the end


def test_live_record_of_nothing_is_an_empty_episode_and_exit_3(tmp_path: Path,
                                                               capsys: pytest.CaptureFixture[str]) -> None:
    import json

    from tests.conftest import free_port

    out = tmp_path / "data"
    rc = ws_cli.main(["record", "--out", str(out), "--duration-s", "1", "--no-progress",
                      *_alone(free_port())])
    assert rc == 3
    assert "no frame arrived on tfm/finger/finger0/frame" in capsys.readouterr().err
    meta = json.loads((out / "ep-00000" / "meta.json").read_text())
    assert meta["status"] == "empty" and "no frame arrived" in meta["error"]


def test_a_bounded_finger_run_that_published_nothing_exits_3(caplog: pytest.LogCaptureFixture) -> None:
    import logging

    from tests.conftest import free_port

    with caplog.at_level(logging.WARNING):
        rc = edge_cli.main(["run", "--source", "sim", "--duration-s", "6", *_alone(free_port())])
    assert rc == 3
    text = "\n".join(r.getMessage() for r in caplog.records)
    assert "no frame from the sim camera source in" in text and "tfm/sim/finger0/camera" in text


@pytest.mark.parametrize("build", [ws_cli.build_parser, edge_cli.build_parser],
                         ids=["tfm-workstation", "finger-edge"])
def test_the_top_level_help_is_plain_text(build: object) -> None:
    """No reStructuredText or developer notes in `PROG --help` (issue 20: it printed backticks)."""
    text = build().format_help()  # type: ignore[operator]
    assert "`" not in text and ":mod:" not in text and ".. " not in text, text


def test_every_sub_action_has_a_description() -> None:
    """`tfm-workstation sim ...` and every other sub-action say what they do in `--help`."""
    for prog, argv, parser in COMMANDS:
        if len(argv) == 2:
            assert (parser.description or "").strip(), f"{prog} {' '.join(argv)} has no description"


def test_heavy_outputs_stay_out_of_git_and_the_defaults_are_light() -> None:
    """Where the outputs go and what the heavy defaults are (issue 20's newcomer findings)."""
    import subprocess

    root = Path(__file__).resolve().parents[1]
    outputs = ["bench.json", "eval.json", "demo.rrd", "run-20261217.rrd", "runs/demo/demo.json",
               "data/x/meta.json"]
    ignored = subprocess.run(["git", "check-ignore", "--no-index", *outputs], cwd=root, capture_output=True,
                             text=True).stdout.split()
    assert sorted(ignored) == sorted(outputs)
    parse = ws_cli.build_parser().parse_args
    assert parse(["eval", "--data", "data/x"]).stride == 4  # it was 1: 6-7 minutes on 2 episodes
    demo = parse(["demo"])
    assert Path(demo.out).parts[0] == "runs", demo.out  # not the repository root


def test_one_flag_vocabulary_across_commands() -> None:
    """The same push spec for run and record, the same --device choices for train and eval,
    --no-progress on every long job (issue 20: each had its own)."""
    parse = ws_cli.build_parser().parse_args
    spec = "linear:0.05:2.0:+1"
    run, rec = parse(["run", "--push", spec]), parse(["record", "--out", "d", "--push", spec])
    assert run.push == rec.push and rec.push.distance_m == 0.05 and rec.push.duration_s == 2.0
    devices = {}
    for name, parser in _subparsers(ws_cli.build_parser()).items():
        for act in parser._actions:
            if "--device" in act.option_strings:
                devices[name] = tuple(act.choices or ())
    assert {"train", "eval"} <= set(devices) and len(set(devices.values())) == 1, devices
    for argv in (["record", "--out", "d"], ["calibrate", "--out", "d"], ["eval", "--data", "d"],
                 ["experiment"]):
        assert parse([*argv, "--no-progress"]).no_progress is True, argv
