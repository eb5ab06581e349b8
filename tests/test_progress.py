"""The progress bar draws on a terminal only: captured output gets no carriage returns."""

from __future__ import annotations

import io

from needle_py._util import progress


class _Terminal(io.StringIO):
    def isatty(self) -> bool:
        return True


def test_no_bar_when_stderr_is_not_a_terminal(monkeypatch) -> None:
    for stream, drawn in ((io.StringIO(), False), (_Terminal(), True)):
        monkeypatch.setattr("sys.stderr", stream)
        with progress.progress_bar(3, "plans", "plan", True) as bar:
            bar.update(3)
        list(progress.progress_iter(range(2), "runs", "run", True))
        assert ("plans" in stream.getvalue()) is drawn and ("runs" in stream.getvalue()) is drawn
