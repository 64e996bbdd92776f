"""Fuzzing the command line: random argument lists never crash, never print a traceback and never
touch an input file.

Each command gets argument lists built from its own options (read off the parser, so new options
are fuzzed too) with values from a vocabulary of real and missing paths, numbers (negative, zero,
nan, inf, huge), parameter groups, choices and random text. ``main(argv)`` must return 0, 1 or 2.
``reproduce`` runs with its study replaced by a stub (a real run takes minutes): its argument
handling is what is fuzzed.
"""

import contextlib
import hashlib
import io
import shutil
from pathlib import Path

import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from hexcal import HexcalError
from hexcal.cli import COMMAND_MODULES, build_parser, main
from hexcal.io import save_geometry, save_measurements
from hexcal.simulation import random_poses, simulate

FUZZ = settings(max_examples=150, deadline=None, derandomize=True,
                suppress_health_check=[HealthCheck.function_scoped_fixture, HealthCheck.too_slow])

#: Valid calls of each command (``{root}`` is the fixture directory); the fuzzer mutates them.
TEMPLATES = {
    "simulate": [["{root}/truth.toml", "-o", "{root}/out/a.csv", "--poses", "random", "--count", "5"],
                 ["{root}/truth.toml", "-o", "{root}/out/a.csv", "--steps", "2", "--repeats", "1"]],
    "ik": [["{root}/truth.toml", "0", "0", "0", "0", "0", "0"],
           ["{root}/truth.toml", "--input", "{root}/data.csv", "-o", "{root}/out/b.csv"]],
    "fk": [["{root}/truth.toml", "30", "30", "30", "30", "30", "30"],
           ["{root}/truth.toml", "--input", "{root}/data.csv", "-o", "{root}/out/b.csv"]],
    "calibrate": [["{root}/start.json", "{root}/data.csv", "--free", "base", "-o", "{root}/out/a.toml",
                   "--max-iterations", "30"]],
    "analyze": [["{root}/truth.toml", "{root}/data.csv", "--free", "base,platform"]],
    "design": [["{root}/truth.toml", "--count", "7", "--free", "base", "-o", "{root}/out/b.csv",
                "--candidates", "30"]],
    "plan": [["{root}/truth.toml", "--poses", "paper", "-o", "{root}/out/b.csv", "--steps", "2",
              "--repeats", "1"]],
    "validate": [["{root}/truth.toml", "{root}/data.csv"]],
    "reproduce": [["-o", "{root}/out/e", "--quick"]],
    "export": [["{root}/truth.toml", "-o", "{root}/out/c.json"],
               ["{root}/truth.toml", "--format", "linuxcnc", "-o", "{root}/out/b.csv"]],
}

NUMBERS = ["0", "1", "2", "3", "7", "30", "-1", "-0.5", "0.001", "1e-3", "-1e-3", "1e-300", "1e300",
           "nan", "-nan", "inf", "-inf", "2.5", "1,2,3", "1,1,2", "3,2,1", "4,5,6", "0,1,2", "12", "60"]
#: Destinations of the options that name files to write.
OUTPUT_DESTS = {"output", "summary", "report", "residuals", "json"}
#: Destinations of the options that name files to read.
INPUT_DESTS = {"input", "poses", "calibration_summary"}
#: Values that most typed options accept.
PLAUSIBLE = ["1", "2", "3", "0.001", "0.01", "10", "30"]
WORDS = ["base", "platform", "offsets", "sensors", "targets", "scale", "base,platform",
         "base,platform,sensors,targets", "tracker-frames", "foo", "", " ", "ml", "paper", "huber", "cauchy",
         "soft_l1", "linear", "random", "worst-joint", "D", "A", "start", "--", "-", "-x", "--nope", "é",
         "a\nb", "30,90", "ml,paper"]


class _Stopped(HexcalError):
    """Raised by the stub that replaces the reproduce study."""


@pytest.fixture(scope="module")
def workdir(tmp_path_factory, freehex, freehex_start):
    """Inputs (geometries, a 30-pose data file, junk) and an ``out`` directory for outputs; the
    directory and the original bytes of its files."""
    root = tmp_path_factory.mktemp("cli-fuzz")
    save_geometry(freehex, root / "truth.toml")
    save_geometry(freehex_start, root / "start.json")
    poses = random_poses(freehex, 30, np.random.default_rng(3))
    save_measurements(simulate(freehex, poses, noise_encoder=1e-3, noise_sensor=1e-3, rng=4), freehex,
                      root / "data.csv")
    (root / "junk.txt").write_bytes(b"l1,l2,l3\n1,2\n\xff\x00garbage\n")
    (root / "empty.csv").write_text("")
    (root / "out").mkdir()
    return root, {path.name: path.read_bytes() for path in root.iterdir() if path.is_file()}


def _inputs(root: Path) -> dict[str, str]:
    return {path.name: hashlib.sha256(path.read_bytes()).hexdigest()
            for path in sorted(root.iterdir()) if path.is_file()}


def _restore(root: Path, pristine: dict[str, bytes]) -> None:
    """Put the fixture back as it was: the original files, nothing else, an empty ``out``."""
    for path in root.iterdir():
        if path.name not in pristine:
            shutil.rmtree(path) if path.is_dir() else path.unlink()
    for name, data in pristine.items():
        if not (root / name).is_file() or (root / name).read_bytes() != data:
            (root / name).write_bytes(data)
    (root / "out").mkdir()


def _writable(argv, command: str) -> set[str]:
    """Paths the call may write: named after an output option and nowhere else (not an input too).

    A token that is the value of an option that names no file (``--free start.json``) is no input.
    """
    actions = {flag: action for action in _subparser(command)._actions for flag in action.option_strings}
    value_of = {k + 1: actions[token].dest for k, token in enumerate(argv[:-1])
                if token in actions and actions[token].nargs != 0}
    named = {k for k, dest in value_of.items() if dest in OUTPUT_DESTS}
    outputs = {argv[k] for k in named}
    elsewhere = {token for k, token in enumerate(argv)
                 if k not in named and value_of.get(k) in (None, *INPUT_DESTS)}
    return {Path(path).name for path in outputs - elsewhere}


def _paths(root: Path) -> list[str]:
    names = ["truth.toml", "start.json", "data.csv", "junk.txt", "empty.csv", "missing.toml", "missing.csv",
             "out/a.toml", "out/b.csv", "out/c.json", "out/d.html", "out/e", "out", "nowhere/f.csv"]
    return [str(root / name) for name in names] + ["paper"]


def _subparser(command: str):
    parser = build_parser()
    action = next(a for a in parser._actions if a.dest == "command")
    return action.choices[command]


def _commands() -> list[str]:
    parser = build_parser()
    action = next(a for a in parser._actions if a.dest == "command")
    return [name for name in TEMPLATES if name in action.choices]


def _argv(command: str, root: Path):
    """A strategy for argument lists of ``command``: a valid call with tokens replaced, dropped or
    added, and options of the command (read off its parser) with values from the vocabulary."""
    parser = _subparser(command)
    options = [a for a in parser._actions if a.option_strings and a.dest != "help"]
    value = st.one_of(st.sampled_from(_paths(root)), st.sampled_from(NUMBERS), st.sampled_from(WORDS),
                      st.text(max_size=6))

    def option_tokens(action):
        flag = st.sampled_from(action.option_strings)
        if action.nargs == 0:
            return flag.map(lambda f: [f])
        likely = (st.sampled_from(list(action.choices)) if action.choices
                  else st.sampled_from(PLAUSIBLE) if action.type is not None else value)
        return st.tuples(flag, st.one_of(likely, value)).map(list)

    def mutate(parts):
        template, edits, added = parts
        tokens = [token.format(root=root) for token in template]
        for position, replacement in edits:
            index = position % (len(tokens) + 1)
            if replacement is None:
                del tokens[index:index + 1]
            else:
                tokens[index:index + 1] = [replacement]
        return [command, *tokens, *(token for pair in added for token in pair)]

    # half of the calls keep the template's tokens, so that many runs get past the argument checks
    edits = st.one_of(st.just([]), st.lists(st.tuples(st.integers(0, 20), st.one_of(st.none(), value)),
                                            min_size=1, max_size=3))
    added = st.one_of(st.just([]), st.lists(st.sampled_from(options).flatmap(option_tokens), min_size=1,
                                            max_size=3))
    return st.tuples(st.sampled_from(TEMPLATES[command]), edits, added).map(mutate)


def _run(argv, root: Path, pristine: dict[str, bytes]) -> None:
    before = _inputs(root)
    stdout, stderr = io.StringIO(), io.StringIO()
    try:
        with contextlib.redirect_stdout(stdout), contextlib.redirect_stderr(stderr):
            code = main(argv)
        err = stderr.getvalue()
        assert code in (0, 1, 2), (argv, code, err)
        assert "Traceback" not in err, (argv, err)
        if code == 2:
            assert err.strip(), argv  # an error is explained
        after = _inputs(root)
        changed = {name for name in before if after.get(name) != before[name]}
        assert changed <= _writable(argv[1:], argv[0]), (argv, changed)
    finally:
        _restore(root, pristine)


def _stub_reproduce(monkeypatch):
    if "hexcal.cli.reproduce_command" not in COMMAND_MODULES:
        return
    from hexcal.cli import reproduce_command

    @contextlib.contextmanager
    def no_executor(**_):
        yield None

    def stopped(settings, *args, **kwargs):
        raise _Stopped(f"stub: would reproduce with {settings}")

    monkeypatch.setattr(reproduce_command, "make_executor", no_executor)
    monkeypatch.setattr(reproduce_command, "reproduce", stopped)


@pytest.mark.parametrize("command", _commands())
def test_random_arguments(workdir, monkeypatch, command):
    root, pristine = workdir
    monkeypatch.chdir(root)  # relative outputs ("0", "base" ...) land here and are cleaned up
    _stub_reproduce(monkeypatch)

    @FUZZ
    @given(argv=_argv(command, root))
    def check(argv):
        _run(argv, root, pristine)

    check()


def test_fuzz_reaches_successful_runs(workdir, monkeypatch):
    """The vocabulary can build valid calls: a fuzzer that only ever produced usage errors tests little."""
    root, _ = workdir
    monkeypatch.chdir(root)
    calls = [
        ["simulate", str(root / "truth.toml"), "-o", str(root / "out/a.csv"), "--poses", "random", "--count", "7"],
        ["ik", str(root / "truth.toml"), "0", "0", "0", "0", "0", "0"],
        ["fk", str(root / "truth.toml"), "--input", str(root / "data.csv"), "-o", str(root / "out/b.csv")],
        ["calibrate", str(root / "start.json"), str(root / "data.csv"), "--free", "base",
         "-o", str(root / "out/a.toml"), "--quiet"],
    ]
    for argv in calls:
        before = _inputs(root)
        with contextlib.redirect_stdout(io.StringIO()), contextlib.redirect_stderr(io.StringIO()):
            assert main(argv) == 0, argv
        assert _inputs(root) == before
