"""``needle-plan simulate``: output, figure, and exit code 2 with one line for user errors."""

from __future__ import annotations

import numpy as np
import pytest

from needle_py.apps.cli import main


def test_simulate_default_scene_writes_a_figure_and_reports_the_target(tmp_path, capsys) -> None:
    assert main(["simulate", "--out", str(tmp_path)]) == 0
    out = capsys.readouterr().out
    assert "target moved" in out and "outcome: FAILURE: collided with 'vessel' in stage 18" in out
    moved = float(out.split("target moved ")[1].split()[0])
    assert moved > 2.0
    png = tmp_path / "simulation.png"
    assert png.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    assert not [p for p in tmp_path.iterdir() if p.name.startswith(".")]  # no temporary left


def test_simulate_given_controls(tmp_path, capsys) -> None:
    controls = tmp_path / "u.csv"
    np.savetxt(controls, np.c_[np.full(34, 2.0), np.r_[[-1.0] * 8, [0.0] * 4, [1.0] * 22]], delimiter=",")
    assert main(["simulate", "--controls", str(controls), "--out", str(tmp_path / "o")]) == 0
    out = capsys.readouterr().out
    assert "34 stages" in out and "outcome: SUCCESS: reached" in out and "collided" not in out


@pytest.mark.parametrize(
    "args, message",
    [
        (["simulate", "missing.toml"], "scene file not found"),
        (["simulate", "nosuchscene"], "no built-in scene"),
        (["simulate", "--controls", "nope.csv"], "controls file not found"),
    ],
)
def test_user_errors_exit_2_with_one_line(args, message, tmp_path, capsys, monkeypatch) -> None:
    monkeypatch.chdir(tmp_path)
    assert main(args) == 2
    err = capsys.readouterr().err.strip()
    assert message in err and "\n" not in err and err.startswith("needle-plan: error:")


def test_invalid_scene_and_bad_controls_exit_2(tmp_path, capsys) -> None:
    bad = tmp_path / "bad.toml"
    bad.write_text("[tissue]\npoisson_ratio = 0.7\n")
    assert main(["simulate", str(bad), "--out", str(tmp_path)]) == 2
    assert "bad.toml" in capsys.readouterr().err
    broken = tmp_path / "broken.toml"
    broken.write_text("[tissue\n")
    assert main(["simulate", str(broken)]) == 2
    controls = tmp_path / "u.txt"
    controls.write_text("1 2 3\n4 5 6\n")
    assert main(["simulate", "--controls", str(controls)]) == 2
    assert "controls must be T rows" in capsys.readouterr().err
    nan = tmp_path / "nan.txt"
    nan.write_text("2 0\nnan 0\n")
    assert main(["simulate", "--controls", str(nan), "--out", str(tmp_path)]) == 2
    assert "controls: contains NaN" in capsys.readouterr().err


def test_unusable_output_directory_exits_2(tmp_path, capsys) -> None:
    blocker = tmp_path / "file"
    blocker.write_text("not a directory")
    assert main(["simulate", "--out", str(blocker / "sub")]) == 2
    assert "cannot create output directory" in capsys.readouterr().err


def test_the_commit_is_read_from_the_checkout_without_running_git(tmp_path) -> None:
    """``result.json``'s provenance.commit: HEAD through a branch, packed refs, a worktree's
    ``.git`` file, a detached HEAD; None for an installed package (no pyproject.toml and python/
    beside it) even inside another repository, and for a checkout without git files."""
    import shutil
    import subprocess
    from pathlib import Path

    from needle_py._util import provenance

    a, b, c = "a" * 40, "b" * 40, "c" * 40
    root = tmp_path / "repo"
    (root / "python" / "needle_py").mkdir(parents=True)
    (root / "pyproject.toml").write_text("")
    assert provenance.git_commit(root) is None
    git = root / ".git"
    (git / "refs" / "heads").mkdir(parents=True)
    (git / "HEAD").write_text("ref: refs/heads/main\n")
    (git / "packed-refs").write_text(f"# pack-refs with: peeled\n{a} refs/heads/main\n")
    assert provenance.git_commit(root) == a
    (git / "refs" / "heads" / "main").write_text(b + "\n")
    assert provenance.git_commit(root) == b
    worktree = tmp_path / "wt"
    shutil.copytree(root / "python", worktree / "python")
    (worktree / "pyproject.toml").write_text("")
    meta = git / "worktrees" / "wt"
    meta.mkdir(parents=True)
    (meta / "HEAD").write_text("ref: refs/heads/topic\n")
    (meta / "commondir").write_text("../..\n")
    (git / "refs" / "heads" / "topic").write_text(c + "\n")
    (worktree / ".git").write_text(f"gitdir: {meta}\n")
    assert provenance.git_commit(worktree) == c
    (meta / "HEAD").write_text(a + "\n")
    assert provenance.git_commit(worktree) == a
    installed = root / "venv" / "site-packages"
    installed.mkdir(parents=True)
    assert provenance.git_commit(installed) is None
    # this package's own checkout, against git itself
    here = Path(provenance.__file__).resolve().parents[3]
    if shutil.which("git") and (here / ".git").exists():
        head = subprocess.run(["git", "-C", str(here), "rev-parse", "HEAD"], capture_output=True, text=True)
        assert provenance.git_commit() == head.stdout.strip()
