"""What ``needle-plan`` prints at each verbosity: the result lines on stdout whatever the level; the
progress messages (INFO) on stdout by default; warnings and errors on stderr, prefixed; ``--quiet``
keeps only the errors and the result lines; ``-v`` adds the DEBUG records on stderr, naming their
logger. The library logs through its module loggers and prints nothing itself."""

from __future__ import annotations

import ast
import logging
import warnings
from pathlib import Path

import pytest

import needle_py
from needle_py.apps import cli

#: Result lines of ``simulate`` on the default scene's straight insertion.
OUTCOME = "outcome: FAILURE: collided with 'vessel' in stage 18, reached"


def test_simulate_prints_progress_by_default_only_results_when_quiet_and_debug_when_verbose(
    tmp_path, capsys
) -> None:
    figure = f"figure: {tmp_path / 'simulation.png'}"
    assert cli.main(["simulate", "--out", str(tmp_path)]) == 0
    default = capsys.readouterr()
    lines = default.out.splitlines()
    assert lines[0].startswith("scene 'default': 3839 nodes, 34 stages") and lines[-2:] == [OUTCOME, figure]
    assert "target moved" in default.out and default.err == ""

    assert cli.main(["simulate", "--quiet", "--out", str(tmp_path)]) == 0
    quiet = capsys.readouterr()
    assert quiet.out.splitlines() == [OUTCOME, figure] and quiet.err == ""

    assert cli.main(["simulate", "-v", "--out", str(tmp_path)]) == 0
    verbose = capsys.readouterr()
    assert verbose.out == default.out
    debug = verbose.err.splitlines()
    assert debug and all(line.startswith("needle-plan: debug: needle_py.") for line in debug), debug
    assert (
        "needle-plan: debug: needle_py.tissue.simulator: simulator of scene 'default': 3839 nodes"
        in verbose.err
    )


def _noisy_simulate(args) -> int:
    """A stand-in for ``simulate``: a library INFO and DEBUG record, a warning, a result line."""
    library = logging.getLogger("needle_py.tissue.simulator")
    library.info("meshing the tissue")
    library.debug("3839 nodes")
    warnings.warn("the tissue moves far", UserWarning, stacklevel=1)
    print("outcome: SUCCESS")
    return 0


@pytest.mark.parametrize(
    "switch, out, err",
    [
        ([], ["meshing the tissue", "outcome: SUCCESS"], ["needle-plan: warning: the tissue moves far"]),
        (["-q"], ["outcome: SUCCESS"], []),
        (
            ["--verbose"],
            ["meshing the tissue", "outcome: SUCCESS"],
            [
                "needle-plan: debug: needle_py.apps.cli: command line: needle-plan simulate --verbose",
                "needle-plan: debug: needle_py.tissue.simulator: 3839 nodes",
                "needle-plan: warning: the tissue moves far",
            ],
        ),
    ],
)
def test_each_level_shows_its_records_on_its_stream(switch, out, err, monkeypatch, capsys) -> None:
    monkeypatch.setattr(cli, "cmd_simulate", _noisy_simulate)
    with warnings.catch_warnings():
        warnings.simplefilter("always")  # the warning each time, not once per location
        assert cli.main(["simulate", *switch]) == 0
    printed = capsys.readouterr()
    assert printed.out.splitlines() == out
    assert printed.err.splitlines() == err
    # The package logger is as it was: nothing configured behind the command's back.
    package = logging.getLogger("needle_py")
    assert package.level == logging.NOTSET and package.propagate
    assert [type(h) for h in package.handlers] == [logging.NullHandler]


def test_errors_show_when_quiet_and_the_switches_exclude_each_other(tmp_path, capsys, monkeypatch) -> None:
    monkeypatch.chdir(tmp_path)
    assert cli.main(["simulate", "-q", "nosuchscene"]) == 2
    printed = capsys.readouterr()
    assert printed.out == "" and printed.err.startswith("needle-plan: error: no built-in scene 'nosuchscene'")
    with pytest.raises(SystemExit) as exit_:
        cli.main(["simulate", "-q", "-v"])
    assert exit_.value.code == 2
    assert "not allowed with argument" in capsys.readouterr().err


def test_quiet_switches_the_progress_bars_off() -> None:
    parser = cli.build_parser()
    assert cli._shared_switches(parser.parse_args(["run", "small"]))["progress"] is True
    assert cli._shared_switches(parser.parse_args(["run", "small", "--quiet"]))["progress"] is False


#: Modules allowed to print: the command line, and the import-time check that runs before its
#: ``main`` can configure logging.
PRINTERS = {"apps/cli.py", "_util/startup.py"}


def test_the_library_prints_nothing() -> None:
    """Every ``print`` call of the package is in :data:`PRINTERS`; the rest logs."""
    package = Path(needle_py.__file__).parent
    found = []
    for path in sorted(package.rglob("*.py")):
        name = path.relative_to(package).as_posix()
        for node in ast.walk(ast.parse(path.read_text(encoding="utf-8"))):
            if isinstance(node, ast.Call) and isinstance(node.func, ast.Name) and node.func.id == "print":
                found.append(f"{name}:{node.lineno}")
    assert found and all(f.split(":")[0] in PRINTERS for f in found), found
