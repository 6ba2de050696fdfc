"""Signs of life of the command line (issue 12, item 4): every subcommand has a
description, every option a help text, `kfalign --version` prints the package's version,
and simulate says how many tracks left the acceptance."""
import argparse
import re
from pathlib import Path

import pytest

from kfalign import __version__
from kfalign.cli import build_parser, main


def subparsers(p):
    for a in p._actions:
        if isinstance(a, argparse._SubParsersAction):
            return a
    return None


def test_every_subcommand_and_option_has_help():
    p = build_parser()
    sp = subparsers(p)
    listed = {c.dest: (c.help or "") for c in sp._choices_actions}
    missing = []
    for name, sub in sp.choices.items():
        if not listed.get(name, "").strip():
            missing.append(f"{name}: no help line in 'kfalign --help'")
        if not (sub.description or "").strip():
            missing.append(f"{name}: no description in 'kfalign {name} --help'")
        for a in sub._actions:
            if isinstance(a, argparse._HelpAction):
                continue
            if not (a.help or "").strip() or a.help == argparse.SUPPRESS:
                missing.append(f"kfalign {name} {'/'.join(a.option_strings) or a.dest}: no help text")
    for a in p._actions:
        if a.option_strings and not isinstance(a, argparse._HelpAction) and not (a.help or "").strip():
            missing.append(f"kfalign {'/'.join(a.option_strings)}: no help text")
    assert not missing, "\n".join(missing)


def test_version(capsys):
    with pytest.raises(SystemExit) as e:
        main(["--version"])
    assert e.value.code == 0
    assert capsys.readouterr().out.strip() == f"kfalign {__version__}"
    text = (Path(__file__).resolve().parents[1] / "pyproject.toml").read_text()
    assert re.search(r'^version = "([^"]+)"', text, re.M).group(1) == __version__


def test_simulate_says_how_many_tracks_left_the_acceptance(tmp_path, capsys):
    assert main(["simulate", "--detector", "velo", "--tracks", "2000", "--seed", "1", "--out", str(tmp_path)]) == 0
    out = capsys.readouterr().out
    m = re.search(r"simulated (\d+) tracks .*; (\d+) of the 2000 generated tracks \(\d+%\) left the acceptance", out)
    assert m, out
    assert int(m.group(1)) + int(m.group(2)) == 2000 and int(m.group(2)) > 0


def test_make_says_what_it_builds_before_the_long_builds():
    import shutil
    import subprocess

    make = shutil.which("make")
    if make is None:
        pytest.skip("no make")
    root = Path(__file__).resolve().parents[1]
    # -n -B: print every recipe line (echo lines included) without running anything
    out = subprocess.run([make, "-n", "-B", "-C", str(root), "build", "rust-test"], capture_output=True,
                         text=True, timeout=60).stdout
    lines = out.splitlines()
    i_build = next(i for i, x in enumerate(lines) if "maturin develop" in x and "echo" not in x)
    i_cargo = next(i for i, x in enumerate(lines) if x.startswith("cargo test"))
    before_build = "\n".join(x for x in lines[:i_build] if x.startswith("echo"))
    before_cargo = "\n".join(x for x in lines[i_build:i_cargo] if x.startswith("echo"))
    assert "building the Rust extension" in before_build and "minutes" in before_build, out
    assert "building and running the Rust tests" in before_cargo and "minutes" in before_cargo, out
    assert " -q" not in lines[i_build]   # maturin's (cargo's) own progress is shown
