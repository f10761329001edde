"""Progress bars readable in a file, and the run log."""

import io

from monocd.engine.progress import PIPE_COLUMNS, RunLog, progress_bar


def test_a_piped_bar_writes_whole_fixed_width_lines():
    stream = io.StringIO()
    bar = progress_bar(range(5), desc="train", stream=stream)
    for _ in bar:
        pass
    bar.close()
    text = stream.getvalue()
    assert "\r" not in text and text.endswith("\n")
    lines = text.splitlines()
    assert lines[-1].startswith("train: 100%") and "5/5" in lines[-1]
    assert all(len(line) <= PIPE_COLUMNS for line in lines)


def test_run_log_echoes_and_appends(tmp_path):
    seen = []
    log = RunLog(tmp_path / "run" / "log.txt", echo=seen.append)
    log("first")
    log.to_file("only in the file")
    log("second")
    assert seen == ["first", "second"]
    assert (tmp_path / "run" / "log.txt").read_text() == "first\nonly in the file\nsecond\n"
