"""trials.png from trials.json's rows (sim/trials_plot.py)."""

from __future__ import annotations

import numpy as np

from sono_drake.sim.trials_plot import _points, plot_trials

PNG_MAGIC = b"\x89PNG\r\n\x1a\n"


def _trial(index, target, success, d0, path, error, actions):
    return dict(
        index=index,
        target=target,
        failed=False,
        success=success,
        d0_mm=d0,
        path_mm=path,
        final_position_error_mm=error,
        actions=actions,
    )


ROWS = [
    _trial(0, "gallbladder", True, 120.0, 150.0, 12.0, 40),
    _trial(1, "gallbladder", False, 300.0, 500.0, 35.0, 150),
    _trial(2, "pancreas", True, 80.0, 90.0, 8.0, 25),
    # From before the path was measured: left out of the path panel only.
    dict(_trial(3, "pancreas", True, 60.0, None, 5.0, 20)),
    dict(index=4, target="pancreas", failed=True, reason="boom", success=False),
    dict(index=5, target="gallbladder", not_run=True, reason="no start", success=False),
]


def test_points_keep_the_trials_with_both_numbers():
    d0, path, success = _points(ROWS[:4], "path_mm")
    assert d0.tolist() == [120.0, 300.0, 80.0]
    assert path.tolist() == [150.0, 500.0, 90.0]
    assert success.tolist() == [True, False, True]
    d0, error, _ = _points(ROWS[:4], "final_position_error_mm")
    assert len(d0) == 4 and np.all(error > 0)


def test_the_picture_is_drawn_and_shows_each_trial(tmp_path):
    out = plot_trials({"trials": ROWS}, tmp_path / "trials.png", budget=150)
    assert out.read_bytes().startswith(PNG_MAGIC)
    assert not list(tmp_path.glob(".*"))  # written atomically
    # The trial that ended without a goal is drawn (hollow): moving it alone,
    # with every count the same, changes the picture.
    moved = [dict(r, d0_mm=200.0) if r["index"] == 1 else r for r in ROWS]
    other = plot_trials({"trials": moved}, tmp_path / "moved.png", budget=150)
    assert other.read_bytes() != out.read_bytes()


def test_rows_from_older_summaries_leave_their_panels_out(tmp_path):
    # Rows without d0 or path keys at all (a trials.json from before them), and
    # one without a final error: drawn, each panel without what it lacks.
    old = [{k: v for k, v in r.items() if k not in ("d0_mm", "path_mm")} for r in ROWS]
    out = plot_trials({"trials": old}, tmp_path / "old.png", budget=150)
    assert out.read_bytes().startswith(PNG_MAGIC)
    no_error = [dict(r, final_position_error_mm=None) for r in ROWS]
    again = plot_trials({"trials": no_error}, tmp_path / "no_error.png", 150)
    assert again.read_bytes().startswith(PNG_MAGIC)
    assert again.read_bytes() != out.read_bytes()


def test_trials_that_never_ran_still_draw(tmp_path):
    rows = [r for r in ROWS if r.get("failed") or r.get("not_run")]
    out = plot_trials({"trials": rows}, tmp_path / "none.png")
    assert out.read_bytes().startswith(PNG_MAGIC)


def test_the_script_draws_several_folders_as_one_set(tmp_path, capsys):
    import json

    from tests.scripts import load_script

    script = load_script("plot_trials")
    folders = []
    for name, rows in (("s0", ROWS[:2]), ("s1", ROWS[2:])):
        folder = tmp_path / name
        folder.mkdir()
        result = {"settings": {"budget": 150}, "trials": rows}
        (folder / "trials.json").write_text(json.dumps(result))
        folders.append(str(folder))
    out = tmp_path / "both.png"
    assert script.main([*folders, "--out", str(out)]) == 0
    assert out.read_bytes().startswith(PNG_MAGIC)
    assert f"({len(ROWS)} trials from 2 folders)" in capsys.readouterr().out
    # The same rows drawn from one set give the same picture.
    whole = plot_trials({"trials": ROWS}, tmp_path / "whole.png", 150)
    assert whole.read_bytes() == out.read_bytes()
    # The budget comes from the folders' settings: another one draws another line.
    (tmp_path / "s0" / "trials.json").write_text(
        json.dumps({"settings": {"budget": 60}, "trials": ROWS[:2]})
    )
    assert script.main([*folders, "--out", str(out)]) == 0
    assert out.read_bytes() != whole.read_bytes()
    # A folder without trials.json: one line and exit code 2.
    assert script.main([str(tmp_path), "--out", str(out)]) == 2
    assert "not a trials.json" in capsys.readouterr().err
