"""The progress bar: frames/s on a stream, in place on a terminal, sparse in a log."""
import io

from torchconic.app.progress import ProgressBar


class _Tty(io.StringIO):
    def isatty(self):
        return True


def test_log_stream_gets_about_ten_lines_with_the_rate():
    stream = io.StringIO()
    bar = ProgressBar("fit", stream=stream)
    for done in range(1, 101):
        bar(done, 100)
    bar.close()
    lines = stream.getvalue().splitlines()
    assert 5 <= len(lines) <= 12
    assert lines[-1].startswith("fit 100/100 [") and "frames/s" in lines[-1]


def test_terminal_redraws_in_place_and_ends_the_line():
    stream = _Tty()
    bar = ProgressBar("fit", stream=stream, width=10)
    for done in range(1, 4):
        bar(done, 3)
    bar.close()
    text = stream.getvalue()
    assert text.count("\r\033[K") == 3 and text.endswith("\n") and "[##########]" in text
