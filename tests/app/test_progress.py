"""The progress bar: counts and frames/s on a stream, in place on a terminal, sparse in a log."""
import io
import re
import time

from torchconic.app.progress import ProgressBar


class _Tty(io.StringIO):
    def isatty(self):
        return True


def _rates(text):
    return [float(r) for r in re.findall(r"([0-9.]+) frames/s", text)]


def test_log_stream_gets_about_ten_lines_with_the_rate():
    stream = io.StringIO()
    bar = ProgressBar("fit", stream=stream)
    for done in range(1, 101):
        bar(done, 100)
    bar.close()
    bar.close()  # a second close (the command's finally) adds nothing
    lines = stream.getvalue().splitlines()
    assert 5 <= len(lines) <= 12 and "\r" not in stream.getvalue()
    assert lines[0].startswith("fit 1/100 [")
    assert lines[-1].startswith("fit 100/100 [" + "#" * 24 + "]") and "frames/s" in lines[-1]
    counts = [int(re.match(r"fit (\d+)/100", line).group(1)) for line in lines]
    assert counts == sorted(counts)


def test_terminal_redraws_in_place_and_ends_the_line():
    stream = _Tty()
    bar = ProgressBar("fit", stream=stream, width=10)
    for done in range(1, 4):
        bar(done, 3)
    bar.close()
    text = stream.getvalue()
    assert text.count("\n") == 1 and text.endswith("\n") and text.count("\r") >= 2
    assert "fit 3/3 [##########]" in text.split("\r")[-1]


def test_rate_counts_only_the_work_since_the_first_call():
    stream = io.StringIO()
    bar = ProgressBar("fit", stream=stream)
    bar(50, 100)  # resuming after 50 frames: they took no time here
    time.sleep(0.2)
    bar(100, 100)
    bar.close()
    lines = stream.getvalue().splitlines()
    assert lines[0].startswith("fit 50/100 [" + "#" * 12 + "." * 12 + "]") and "? frames/s" in lines[0]
    assert lines[-1].startswith("fit 100/100 [")
    assert 1 < _rates(lines[-1])[0] <= 250  # 50 frames in >= 0.2 s; counting all 100 would give > 400


def test_clear_erases_the_line_and_the_next_call_redraws_it():
    stream = _Tty()
    bar = ProgressBar("overlay", stream=stream)
    bar(1, 2)
    bar.clear()
    assert stream.getvalue().endswith("\r") and stream.getvalue().split("\r")[-2].strip() == ""
    bar(2, 2)
    assert stream.getvalue().split("\r")[-1].startswith("overlay 2/2 [")
    bar.close()
    log = io.StringIO()
    quiet = ProgressBar("fit", stream=log)
    quiet.clear()
    quiet.close()  # never drawn: nothing to erase or end
    quiet(1, 2)
    quiet.clear()  # in a log there is no line to erase
    assert log.getvalue() == "fit 1/2 [" + "#" * 12 + "." * 12 + "] ? frames/s, ? left\n"
