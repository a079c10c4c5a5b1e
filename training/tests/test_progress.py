"""Progress in a log: plain lines, no carriage returns (issue 20)."""

from ascore_train.progress import progress


def test_progress_off_a_terminal_prints_a_line_at_every_tenth_and_no_carriage_return(capsys):
    assert list(progress(range(25), "evaluate")) == list(range(25))  # pytest's stderr is not a terminal
    err = capsys.readouterr().err
    assert "\r" not in err
    assert err.splitlines() == [f"evaluate: {n}/25 frames" for n in (2, 4, 6, 8, 10, 12, 14, 16, 18, 20, 22, 24, 25)]
    assert list(progress([1, 2], "map", enabled=False)) == [1, 2] and capsys.readouterr().err == ""
