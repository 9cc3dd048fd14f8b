"""sono-drake inspect: the topic table, the metadata, --json, the traces PNG, and one
error line with exit code 2 for a file that is no log."""

from __future__ import annotations

import json
from dataclasses import replace

import numpy as np
import pytest

from sono_drake.cli import main
from sono_drake.logs.mcap_io import McapLog
from sono_drake.logs.plots import plot_traces, read_traces

PNG_MAGIC = b"\x89PNG\r\n\x1a\n"


def test_inspect_prints_topics_and_metadata_and_writes_the_plot(
    every_method_log, tmp_path, capsys
):
    out_png = tmp_path / "plots" / "traces.png"
    assert main(["inspect", str(every_method_log), "--plot", str(out_png)]) == 0
    printed = capsys.readouterr().out
    for topic in ("/tf", "/probe/wrench", "/planner/status", "/us/sector", "/log"):
        assert topic in printed
    assert "foxglove.FrameTransforms" in printed
    assert "scenario: name, seed" in printed
    assert "finished" in printed
    data = out_png.read_bytes()
    assert data.startswith(PNG_MAGIC) and len(data) > 10_000
    assert list(out_png.parent.iterdir()) == [out_png]  # no temporary file left


def test_inspect_json_is_the_summary(every_method_log, capsys):
    assert main(["inspect", str(every_method_log), "--json"]) == 0
    summary = json.loads(capsys.readouterr().out)
    assert summary["valid"] is True
    assert {e["topic"] for e in summary["topics"]} >= {"/tf", "/planner/timing"}


def _one_error_line(capsys, argv: list[str]) -> str:
    code = main(argv)
    captured = capsys.readouterr()
    assert code == 2
    lines = captured.err.splitlines()
    assert len(lines) == 1, captured.err
    assert lines[0].startswith("sono-drake inspect: error: ")
    return lines[0]


def test_a_file_that_is_no_log_is_one_error_line(tmp_path, capsys):
    bad = tmp_path / "bad.mcap"
    bad.write_text("this is not MCAP\n" * 3)
    assert "not an MCAP file" in _one_error_line(capsys, ["inspect", str(bad)])
    missing = tmp_path / "missing.mcap"
    assert "does not exist" in _one_error_line(capsys, ["inspect", str(missing)])


def test_a_log_that_cannot_be_read_is_one_error_line(tmp_path, capsys, monkeypatch):
    """A log without read permission gave a traceback."""
    from sono_drake.logs import mcap_read

    log = tmp_path / "locked.mcap"
    log.write_bytes(b"\x89MCAP0\r\n")

    def refused(path, *args, **kwargs):
        raise PermissionError(13, "Permission denied", str(path))

    monkeypatch.setattr(mcap_read, "open", refused, raising=False)
    line = _one_error_line(capsys, ["inspect", str(log)])
    assert f"cannot read log {log}: Permission denied" in line


def test_a_plot_name_without_png_is_refused_before_reading(every_method_log, capsys):
    line = _one_error_line(
        capsys, ["inspect", str(every_method_log), "--plot", "x.jpg"]
    )
    assert "--plot" in line


def test_inspect_reports_a_truncated_log(every_method_log, tmp_path, capsys):
    cut = tmp_path / "cut.mcap"
    cut.write_bytes(every_method_log.read_bytes()[:-10])
    assert main(["inspect", str(cut), "--plot", str(tmp_path / "t.png")]) == 0
    assert "TRUNCATED" in capsys.readouterr().out


def test_inspect_says_when_the_run_writing_the_log_raised(tmp_path, capsys):
    """A log finished by an exception is a valid file: inspect used to call it
    just "finished", hiding that its run aborted."""
    path = tmp_path / "aborted.mcap"
    try:
        with McapLog(path) as log:
            log.json("/planner/status", 0.0, {"mode": "planning"})
            raise RuntimeError("solver failed")
    except RuntimeError:
        pass
    assert main(["inspect", str(path)]) == 0
    first = capsys.readouterr().out.splitlines()[0]
    assert "finished, run aborted by RuntimeError" in first


def test_every_panel_without_data_still_draws(tmp_path):
    path = tmp_path / "empty.mcap"
    with McapLog(path) as log:
        log.log(0.0, "info", "x", "nothing else")
    traces = read_traces(path)
    assert len(traces.wrench_t_s) == 0 and traces.mode == ()
    out = plot_traces(path, tmp_path / "empty.png")
    assert out.read_bytes().startswith(PNG_MAGIC)


def test_traces_come_from_the_log_alone(every_method_log):
    traces = read_traces(every_method_log)
    assert list(traces.normal_force_n) == [5.5, 5.5, 5.5]
    assert list(traces.normal_force_sensed_n) == [5.6, 5.6, 5.6]
    assert list(traces.force_band_low_n) == [5.0] * 3
    assert list(traces.compute_ms) == [181.5]
    assert traces.mode == ("planning",)


def test_the_handles_contact_is_read_and_drawn(tmp_path):
    """True / false per /probe/wrench message as 1 / 0, NaN in a log from before
    the field; the force panel shades the times the handle touched."""
    from .conftest import WRENCH

    path = tmp_path / "handle.mcap"
    new = (
        "handle_contact",
        "handle_force_n",
        "handle_normal_force_n",
        "normal_force_sensed_n",
    )
    old = {k: v for k, v in WRENCH.items() if k not in new}
    with McapLog(path) as log:
        for t, touching, share in (
            (0.0, False, 0.0),
            (0.05, True, 0.5),
            (0.1, True, 1.25),
            (0.15, False, 0.0),
        ):
            message = dict(
                WRENCH,
                handle_contact=touching,
                handle_force_n=[0.0, 0.0, -share],
                handle_normal_force_n=share,
            )
            log.json("/probe/wrench", t, message)
        log.json("/probe/wrench", 0.2, old)
    traces = read_traces(path)
    assert traces.handle_contact[:4].tolist() == [0.0, 1.0, 1.0, 0.0]
    assert traces.handle_normal_force_n[:4].tolist() == [0.0, 0.5, 1.25, 0.0]
    assert np.isnan(traces.handle_contact[4])
    assert np.isnan(traces.handle_normal_force_n[4])
    assert np.isnan(traces.normal_force_sensed_n[4])
    out = plot_traces(traces, tmp_path / "handle.png")
    assert out.read_bytes().startswith(PNG_MAGIC)
    # The same log with the handle never touching draws a different picture.
    clear = replace(traces, handle_contact=np.zeros(5))
    unshaded = plot_traces(clear, tmp_path / "clear.png")
    assert unshaded.read_bytes() != out.read_bytes()


def test_the_sensors_reading_is_drawn_where_it_differs_from_the_true_force(tmp_path):
    from .conftest import WRENCH

    path = tmp_path / "sensed.mcap"
    with McapLog(path) as log:
        for k in range(6):
            log.json("/probe/wrench", 0.05 * k, dict(WRENCH, normal_force_sensed_n=5.5))
    ideal = read_traces(path)
    assert ideal.normal_force_sensed_n.tolist() == ideal.normal_force_n.tolist()
    # A reading within SENSED_DRAWN_ABOVE_N of the true force is not drawn; a
    # biased one is.
    close = replace(ideal, normal_force_sensed_n=ideal.normal_force_n + 0.01)
    biased = replace(ideal, normal_force_sensed_n=ideal.normal_force_n + 0.5)
    pictures = {
        name: plot_traces(traces, tmp_path / f"{name}.png").read_bytes()
        for name, traces in (("ideal", ideal), ("close", close), ("biased", biased))
    }
    assert pictures["close"] == pictures["ideal"]
    assert pictures["biased"] != pictures["ideal"]


def _scripted_trial(path):
    """A log of 10 /probe/wrench samples 0.05 s apart and three planner
    statuses: approaching until 0.1 s, planning from 0.1 s, goal_reached at
    0.4 s. While scanning (0.1-0.35 s: six samples) the force is 5, 6, 7, 9, 6, 6
    N (band 4..8: five of six in), the sensor reads 0.25 N low and the handle
    touches in the last two, carrying 1 and 2 N."""
    from .conftest import WRENCH

    force = [0.0, 0.0, 5.0, 6.0, 7.0, 9.0, 6.0, 6.0, 6.0, 6.0]
    with McapLog(path) as log:
        log.json("/planner/status", 0.0, {"mode": "approaching", "actions": 0})
        log.json("/planner/status", 0.1, {"mode": "planning", "actions": 0})
        log.json("/planner/timing", 0.1, {"tick": 1, "compute_ms": 20.0})
        log.json("/planner/timing", 0.2, {"tick": 2, "compute_ms": 40.0})
        log.json("/planner/status", 0.4, {"mode": "goal_reached", "actions": 7})
        for k, f in enumerate(force):
            touching = k in (6, 7)
            message = dict(
                WRENCH,
                normal_force_n=f,
                normal_force_sensed_n=f - 0.25,
                force_band_n=[4.0, 8.0],
                handle_contact=touching,
                handle_normal_force_n={6: 1.0, 7: 2.0}.get(k, 0.0),
            )
            log.json("/probe/wrench", 0.05 * k, message)


def test_a_trials_figures_come_from_its_log(tmp_path, capsys):
    from sono_drake.commands.inspect_log import trial_lines
    from sono_drake.logs.plots import log_figures

    path = tmp_path / "trial.mcap"
    _scripted_trial(path)
    figures = log_figures(read_traces(path))
    assert figures["mode"] == "goal_reached" and figures["actions"] == 7
    assert figures["scanning_samples"] == 6
    assert figures["force_mean_n"] == pytest.approx(39.0 / 6)
    assert figures["force_max_n"] == 9.0
    assert figures["in_band_fraction"] == pytest.approx(5 / 6)
    assert figures["sensor_offset_median_n"] == pytest.approx(-0.25)
    assert figures["handle_contact_fraction"] == pytest.approx(2 / 6)
    assert figures["handle_normal_mean_n"] == pytest.approx(1.5)
    assert figures["ticks_planned"] == 2
    assert figures["compute_ms_median"] == pytest.approx(30.0)
    lines = trial_lines(figures)
    assert lines[1] == "  last planner status: goal_reached after 7 actions, from 0.4 s"
    assert "mean 6.50 N, max 9.00 N, 83.3 % in its band" in lines[2]
    assert lines[3] == "  F/T sensor: reads 0.25 N below the true force (median)"
    assert lines[4] == (
        "  probe's handle touching: 33.3 % of the scanning time, carrying 1.50 N "
        "of the force meanwhile"
    )
    assert lines[5] == "  planner: 2 ticks planned, compute median 30 ms, max 40 ms"
    # The command prints them after the metadata, and --json carries them.
    assert main(["inspect", str(path)]) == 0
    assert capsys.readouterr().out.splitlines()[-len(lines) :] == lines
    assert main(["inspect", str(path), "--json"]) == 0
    assert json.loads(capsys.readouterr().out)["trial"]["actions"] == 7


def test_a_log_without_a_trial_prints_no_trial_figures(tmp_path, capsys):
    from sono_drake.commands.inspect_log import trial_lines
    from sono_drake.logs.plots import log_figures

    path = tmp_path / "empty.mcap"
    with McapLog(path) as log:
        log.log(0.0, "info", "x", "nothing else")
    figures = log_figures(read_traces(path))
    assert figures["mode"] is None and figures["force_mean_n"] is None
    assert trial_lines(figures) == []


def test_the_printout_of_edge_cases():
    from sono_drake.commands.inspect_log import trial_lines

    base = dict(
        mode="goal_reached",
        actions=3,
        time_s=1.0,
        scanning_samples=4,
        force_mean_n=6.0,
        force_max_n=6.5,
        in_band_fraction=1.0,
        sensor_offset_median_n=1e-5,
        handle_contact_fraction=0.0,
        handle_normal_mean_n=None,
        ticks_planned=0,
        compute_ms_median=None,
        compute_ms_max=None,
    )
    lines = trial_lines(base)
    # An ideal sensor matches; a handle that never touched and a planner that
    # never planned print nothing.
    assert lines[-1].startswith("  F/T sensor: matches the true force")
    assert len(lines) == 4
    biased = trial_lines(dict(base, sensor_offset_median_n=0.2))
    assert biased[-1] == "  F/T sensor: reads 0.20 N above the true force (median)"
    brushed = trial_lines(
        dict(base, handle_contact_fraction=0.1, handle_normal_mean_n=-0.001)
    )
    assert brushed[-1].endswith("carrying under 0.01 N of the force meanwhile")
    # A trial that never scanned.
    never = trial_lines(dict(base, mode="safety_stop", scanning_samples=0))
    assert never[-1] == "  while scanning: no samples (the probe never scanned)"


def test_non_finite_forces_and_bands_are_left_out_of_the_figures(tmp_path):
    from sono_drake.logs.plots import log_figures

    from .conftest import WRENCH

    path = tmp_path / "nan.mcap"
    with McapLog(path) as log:
        log.json("/planner/status", 0.0, {"mode": "planning", "actions": 0})
        for k, (force, band) in enumerate(
            ((6.0, [4.0, 8.0]), (None, [4.0, 8.0]), (9.0, [4.0, 8.0]), (5.0, None))
        ):
            message = dict(WRENCH, normal_force_n=force, force_band_n=band)
            log.json("/probe/wrench", 0.05 * k, message)
    figures = log_figures(read_traces(path))
    assert figures["scanning_samples"] == 4
    assert figures["force_mean_n"] == pytest.approx(20.0 / 3)
    assert figures["force_max_n"] == 9.0
    # Of the two samples with a force and a band, one is in it.
    assert figures["in_band_fraction"] == pytest.approx(0.5)
    json.dumps(figures, allow_nan=False)  # valid JSON: no NaN


@pytest.mark.parametrize(
    "payload, reason",
    [
        (b'{"force_band_n": [1], "normal_force_n": 2.0}', "trace layout"),
        (b"[1, 2, 3]", "not an object"),
        (b"not json at all", "not valid JSON"),
    ],
)
def test_another_tools_log_with_a_trace_topic_name_still_lists(
    tmp_path, capsys, payload, reason
):
    """A log written by another tool that uses /probe/wrench in its own way: the
    topic table and metadata are printed, the trial figures are said to be
    unavailable (one line, with why), and --plot fails in one line, exit 2."""
    from mcap.writer import Writer

    path = tmp_path / "other.mcap"
    with open(path, "wb") as stream:
        writer = Writer(stream)
        writer.start(profile="", library="another tool")
        schema = writer.register_schema("Wrench", "jsonschema", b"{}")
        channel = writer.register_channel("/probe/wrench", "json", schema)
        for k in range(3):
            writer.add_message(channel, k * 10**8, payload, k * 10**8)
        writer.finish()
    assert main(["inspect", str(path)]) == 0
    out = capsys.readouterr().out
    assert "/probe/wrench" in out
    unavailable = [line for line in out.splitlines() if "unavailable" in line]
    assert len(unavailable) == 1 and reason in unavailable[0]
    assert main(["inspect", str(path), "--json"]) == 0
    report = json.loads(capsys.readouterr().out)
    assert report["trial"] is None and reason in report["trial_unavailable"]
    plot = tmp_path / "plot.png"
    assert reason in _one_error_line(
        capsys, ["inspect", str(path), "--plot", str(plot)]
    )
    assert not plot.exists()
