"""The closed-loop navigation diagram: smoke runs, MCAP, determinism, safety."""

from __future__ import annotations

import json
from dataclasses import replace

import numpy as np
import pytest

from sono_drake.sim.scenario import DIAGRAMS_DIR, load_scenario, scenario_names

NAVIGATION_FILE = DIAGRAMS_DIR / "navigation.yaml"
# A coarser label grid keeps the setup (target-view search) quick in tests.
FAST = "{patient: {spacing_mm: 3.0}, navigation: {hold_after_end: 0.2}}"

EXPECTED_TOPICS = {
    "/tf": "foxglove.FrameTransforms",
    "/probe/pose": "foxglove.PoseInFrame",
    "/probe/pose_desired": "foxglove.PoseInFrame",
    "/arm/joint_states": "foxglove.JointStates",
    "/us/sector": "foxglove.RawImage",
    "/scene/phantom": "foxglove.SceneUpdate",
    "/scene/plan": "foxglove.SceneUpdate",
    "/log": "foxglove.Log",
    "/probe/wrench": "sono_drake.ProbeWrench",
    "/planner/timing": "sono_drake.PlannerTiming",
    "/planner/status": "sono_drake.PlannerStatus",
    "/anatomy_graph/observed": "sono_drake.AnatomyGraphObserved",
    "/anatomy_graph/imagined": "sono_drake.AnatomyGraphImagined",
}


def fast_scenario(name="default", text=""):
    merged = FAST if not text else FAST[:-1] + ", " + text[1:]
    return load_scenario(NAVIGATION_FILE, name, merged)


@pytest.fixture(scope="module")
def setup(phantom_cache):
    from sono_drake.sim.navigation import prepare_navigation

    return prepare_navigation(fast_scenario(), cache_dir=phantom_cache)


@pytest.fixture(scope="module")
def default_run(tmp_path_factory, phantom_cache):
    """One short default trial through the CLI (4 s simulated)."""
    from sono_drake.cli import main

    out = tmp_path_factory.mktemp("nav_default")
    (out / "replay.html").write_text("an earlier run's replay")
    code = main(
        [
            "run",
            "--scenario_text",
            FAST,
            "--duration",
            "4.0",
            "--out",
            str(out),
            "--cache-dir",
            str(phantom_cache),
            "--no-replay",
        ]
    )
    assert code == 0
    return out


def simulate(setup, scenario, duration, phantom_cache, context_hook=None):
    from sono_drake.sim.diagram import build_navigation_diagram
    from sono_drake.sim.navigation import simulate_navigation

    handles = build_navigation_diagram(scenario, setup, cache_dir=phantom_cache)
    return handles, simulate_navigation(handles, scenario, duration=duration)


def test_every_navigation_scenario_smoke_runs(setup, phantom_cache):
    from sono_drake.planning.closed_loop import PlannerMode

    names = scenario_names(NAVIGATION_FILE)
    assert "default" in names
    for name in names:
        scenario = fast_scenario(name)
        assert scenario.navigation.enabled, name
        from sono_drake.sim.navigation import prepare_navigation

        own = (
            setup
            if name == "default"
            else prepare_navigation(scenario, cache_dir=phantom_cache)
        )
        handles, traces = simulate(own, scenario, 2.5, phantom_cache)
        assert traces.simulated_s == pytest.approx(2.5), name
        assert np.isfinite(traces.state).all(), name
        modes = {tuple(PlannerMode)[int(m)] for m in traces.planner[:, 0]}
        assert PlannerMode.SAFETY_STOP not in modes, name
        # The exact graph's d_goal is kept per tick under observation noise only.
        exact = handles.planner.exact_d_goals
        if scenario.navigation.observation_noise > 0:
            assert exact and set(exact) <= set(handles.planner.records), name
            assert all(np.isfinite(d) and d >= 0 for d in exact.values()), name
        else:
            assert exact == {}, name


def test_run_writes_its_outputs_and_summary(default_run):
    summary = json.loads((default_run / "summary.json").read_text())
    for name in ("log.mcap", "traces.png", "scenario.yaml"):
        assert (default_run / name).stat().st_size > 0, name
    # The earlier run's replay is gone: this one (--no-replay) wrote none.
    assert not (default_run / "replay.html").exists()
    assert "replay.html" not in summary["outputs"]
    assert summary["target"] == "gallbladder"
    assert summary["timing"]["simulated_s"] == pytest.approx(4.0)
    # scenario.yaml reproduces the run: --duration is in it (it kept 0, so the
    # same file ran the whole budget's 161 s).
    from sono_drake.sim.scenario import load_scenario, scenario_names

    (name,) = scenario_names(default_run / "scenario.yaml")
    again = load_scenario(default_run / "scenario.yaml", name)
    assert again.simulation_duration == 4.0
    assert summary["force"]["band_n"] == [4.0, 8.0]
    # The probe pressed the phantom at the target force while scanning (the
    # station holds 6.00 N on average while sliding, docs/closed_loop.md; this
    # 4 s run measured 5.998 N).
    assert summary["force"]["scanning_mean_n"] == pytest.approx(6.0, abs=0.1)
    # The default's F/T sensor is ideal: it read the true force.
    assert summary["force"]["sensed_scanning_mean_n"] == pytest.approx(
        summary["force"]["scanning_mean_n"], abs=0.01
    )
    assert summary["planner"]["compute_ms_median"] > 0
    assert not summary["safety"]["safety_stop"]
    # Every plan's 8 branches ended one of the named ways.
    from sono_drake.planning.planner import INVALID_CHECKS

    ends = summary["branch_ends"]
    assert summary["plans"] >= 1 and sum(ends.values()) == 8 * summary["plans"]
    assert set(ends) <= {"goal", "limit", *INVALID_CHECKS}
    # The joints' room, from the run's traces, agrees with the MCAP's joint
    # states (5 Hz) to within what a joint turns between two of those samples.
    from sono_drake.logs.mcap_read import read_protobuf_topic
    from sono_drake.sim.navigation import joint_room

    joints = summary["joints"]
    assert joints["samples"] > 0 and 0.0 <= joints["zone_share"] <= 1.0
    messages = read_protobuf_topic(default_run / "log.mcap", "/arm/joint_states")
    q = np.array([[j.position for j in m.joints] for _, m in messages])
    lower = -np.radians([170.0, 120, 170, 120, 170, 120, 175])  # the iiwa 14's
    from_log = joint_room(q, lower, -lower, joints["soft_zone_margin_rad"])
    np.testing.assert_allclose(
        joints["min_room_deg"], from_log["min_room_deg"], atol=1.0
    )


def test_the_final_position_error_is_measured_on_the_skin(default_run, setup):
    """The phantom indents ~7 mm under the probe; the error is taken from the pose
    the loop reads, on the skin, as the target views and d0 are."""
    summary = json.loads((default_run / "summary.json").read_text())
    p = np.asarray(summary["X_BP_final"])[:3, 3]
    surface = setup.patient.scene.surface
    assert surface.closest_points(p[None])[2][0] < 1e-4
    # The errors are taken from that pose: to the nearest target-view position,
    # and to the triangle the three positions span (here sampled on a
    # barycentric grid, 1/400 of an edge apart, which can only lie farther).
    views = setup.patient.views_B[:, :3, 3]
    assert len(views) == 3  # the triangle below is the region they span
    nearest = 1e3 * np.linalg.norm(views - p, axis=1).min()
    assert summary["final_position_error_mm"] == pytest.approx(nearest, abs=1e-3)
    n = 400
    i, j = np.mgrid[0 : n + 1, 0 : n + 1].reshape(2, -1)
    keep = i + j <= n
    a, b = i[keep] / n, j[keep] / n
    samples = (
        (1 - a - b)[:, None] * views[0] + a[:, None] * views[1] + b[:, None] * views[2]
    )
    sampled = 1e3 * np.linalg.norm(samples - p, axis=1).min()
    edge = 1e3 * np.linalg.norm(views - np.roll(views, 1, axis=0), axis=1).max()
    region = summary["final_region_error_mm"]
    assert region <= summary["final_position_error_mm"] + 1e-3
    assert region - 1e-3 <= sampled <= region + edge / n + 1e-3


def test_the_nearest_approach_is_taken_over_the_ticks_poses(default_run, setup):
    """nearest_view_mm: the least distance from the probe's poses at the planner
    ticks to a target-view position; the first tick's pose is the start's."""
    from pydrake.common.eigen_geometry import Quaternion
    from pydrake.math import RotationMatrix

    from sono_drake.logs.mcap_read import read_json_topics, read_protobuf_topic

    summary = json.loads((default_run / "summary.json").read_text())
    nearest = summary["nearest_view_mm"]
    assert 0.0 < nearest <= summary["start_position_error_mm"] + 1.0
    # The same from the log: the probe's poses (W) nearest each scanning tick.
    ticks = read_json_topics(default_run / "log.mcap", ["/planner/status"])
    times = [t for t, m in ticks["/planner/status"] if m["mode"] != "approaching"]
    poses = read_protobuf_topic(default_run / "log.mcap", "/probe/pose")
    pose_times = np.array([t for t, _ in poses])
    p_W = np.array([[m.pose.position.x, m.pose.position.y, m.pose.position.z]
                    for _, m in poses])  # fmt: skip
    (B, *_) = [  # world -> B is fixed; /tf messages carry subsets of the tree
        x
        for _, tf in read_protobuf_topic(default_run / "log.mcap", "/tf")
        for x in tf.transforms
        if x.child_frame_id == "B"
    ]
    q, t = B.rotation, B.translation
    R_WB = RotationMatrix(Quaternion(q.w, q.x, q.y, q.z)).matrix()
    p_B = (p_W - [t.x, t.y, t.z]) @ R_WB
    at_ticks = p_B[np.abs(pose_times[:, None] - np.array(times)).argmin(0)]
    views = setup.patient.views_B[:, :3, 3]
    from_log = 1e3 * np.linalg.norm(at_ticks[:, None] - views, axis=2).min()
    # The log's poses are the pressed ones, the summary's projected onto the skin:
    # the indentation is along the normal, nearly square to the way to a view.
    assert nearest == pytest.approx(from_log, abs=2.0)


def test_a_trial_that_ends_without_a_hold_is_summarised_at_its_end(
    setup, tmp_path, phantom_cache
):
    from sono_drake.sim.navigation import run_navigation

    scenario = fast_scenario(text="{navigation: {budget: 2, hold_after_end: 0.0}}")
    summary = run_navigation(
        scenario, tmp_path, cache_dir=phantom_cache, replay=False, volume=setup.volume
    )
    # The log (and so the summary) holds the tick that ended the trial.
    assert summary["outcome"] == "no_goal"
    assert summary["actions"] == 2
    # So does the MCAP log: its last status is the end (with no hold it used to
    # stop at the tick before, the MCAP recorder publishing at 20 Hz).
    from sono_drake.logs.mcap_read import read_json_topics

    status = read_json_topics(tmp_path / "log.mcap", ["/planner/status"])
    assert status["/planner/status"][-1][1]["mode"] == "no_goal"


def test_a_refused_run_leaves_the_earlier_run_and_a_failed_one_removes_it(
    setup, tmp_path, monkeypatch
):
    """A misspelt target deleted the earlier run's results before it was refused
    (`sono-drake run` twice into out/default).  Settings refused in the setup
    leave the earlier run whole; a run that fails after it leaves none of the
    earlier run's files, which would pass for its own."""
    from sono_drake.sim.navigation import RUN_OUTPUTS, NavigationError, run_navigation

    # A scan run's traces.csv too: the summary listed it among this run's outputs.
    earlier = (*RUN_OUTPUTS, "traces.csv")
    for name in earlier:
        (tmp_path / name).write_text("an earlier run's")
    scenario = fast_scenario(text="{navigation: {target: spleen}}")
    with pytest.raises(NavigationError, match="spleen"):
        run_navigation(scenario, tmp_path, replay=False, volume=setup.volume)
    assert sorted(p.name for p in tmp_path.iterdir()) == sorted(earlier)
    assert {(tmp_path / name).read_text() for name in earlier} == {"an earlier run's"}

    def fails(*args, **kwargs):
        raise RuntimeError("the diagram failed")

    import sono_drake.sim.diagram as diagram

    monkeypatch.setattr(diagram, "build_navigation_diagram", fails)
    with pytest.raises(RuntimeError, match="the diagram failed"):
        run_navigation(fast_scenario(), tmp_path, replay=False, volume=setup.volume)
    # What is left is this run's own start (its scenario and aborted log) only.
    assert not {p.name for p in tmp_path.iterdir()} & {
        "summary.json",
        "replay.html",
        "traces.png",
        "traces.csv",
    }
    assert (tmp_path / "scenario.yaml").read_text() != "an earlier run's"


def test_too_few_candidates_for_the_default_spread_all_spread():
    from sono_drake.sim.navigation import planner_config_for

    config = planner_config_for(fast_scenario(text="{navigation: {candidates: 2}}"))
    assert config.candidates == 2 and config.spread_candidates == 2


def test_mcap_has_the_topics_schemas_and_monotone_times(default_run):
    from mcap.reader import make_reader
    from mcap_protobuf.decoder import DecoderFactory

    times: dict[str, list[int]] = {}
    schemas: dict[str, str] = {}
    decoded = 0
    with open(default_run / "log.mcap", "rb") as stream:
        reader = make_reader(stream, decoder_factories=[DecoderFactory()])
        metadata = {record.name: record.metadata for record in reader.iter_metadata()}
        protobuf = DecoderFactory()
        # In the file's order: log-time order would sort the times checked below.
        for schema, channel, message in reader.iter_messages(log_time_order=False):
            times.setdefault(channel.topic, []).append(message.log_time)
            schemas[channel.topic] = schema.name
            if channel.message_encoding == "protobuf":
                proto = protobuf.decoder_for("protobuf", schema)(message.data)
                assert type(proto).DESCRIPTOR.full_name == schema.name
                decoded += 1
            else:
                assert channel.message_encoding == "json"
                data = json.loads(message.data)
                assert isinstance(data, dict)
                if channel.topic == "/planner/timing":
                    assert len(data["branch_ends"]) == data["branches"]
                    assert data["reaching"] == data["branch_ends"].count("goal")
    assert schemas == EXPECTED_TOPICS
    # Every JSON message obeys the JSON Schema the log carries for its topic.
    import jsonschema

    with open(default_run / "log.mcap", "rb") as stream:
        reader = make_reader(stream)
        checked = 0
        for schema, channel, message in reader.iter_messages():
            if channel.message_encoding == "json":
                jsonschema.validate(json.loads(message.data), json.loads(schema.data))
                checked += 1
    assert checked > 50
    for topic, stamps in times.items():
        assert all(b >= a for a, b in zip(stamps, stamps[1:], strict=False)), topic
    assert decoded > 100
    for record in ("versions", "scenario", "plant_config", "sensing", "checkpoint"):
        assert record in metadata, record
    assert metadata["log_end"]["status"] == "complete"
    assert len(metadata["checkpoint"]["weights_sha256"]) == 64


def test_the_replay_draws_the_followed_plans_each_until_the_next():
    from types import SimpleNamespace

    from sono_drake.sim.navigation import followed_plan_lines

    def plan(x):
        path = np.array([[x, 0.0, 0.0], [x, 0.01, 0.0]])
        return SimpleNamespace(branch_paths_B=(path, path + 1), chosen=0)

    def tick(k, following, new=None):
        return SimpleNamespace(tick=k, time_s=0.5 * k, following=following, plan=new)

    records = [
        tick(1, None, plan(0.1)),  # computed, released one period later
        tick(2, 1, plan(0.2)),  # plan 2 is set aside when released at tick 3
        tick(3, 1),
        tick(4, None),  # a local move drops the followed plan
        tick(5, 5, plan(0.5)),  # zero latency: followed at once
        tick(6, 5),
    ]
    X_WB = np.eye(4)
    X_WB[:3, 3] = [0.0, 0.0, 1.0]
    lines = followed_plan_lines(records, X_WB)
    assert [line["time_s"] for line in lines] == [1.0, 2.5]
    assert lines[0]["until_s"] == 2.0 and "until_s" not in lines[1]
    assert lines[0]["points"][0] == pytest.approx([0.1, 0.0, 1.0])
    assert lines[1]["points"][0] == pytest.approx([0.5, 0.0, 1.0])


def test_the_log_draws_the_followed_plan_not_one_set_aside():
    """/scene/plan shows the plan the probe follows, from the tick it is released,
    the same plans and times as the replay's lines; a set-aside plan is never
    drawn and a local move clears the scene."""
    from types import SimpleNamespace

    from pydrake.math import RigidTransform

    from sono_drake.graph.schema import DEFAULT_SCHEMA
    from sono_drake.sim.navigation import followed_plan_lines
    from sono_drake.sim.systems.mcap_recorder import McapRecorder

    class Log:
        def __init__(self):
            self.calls = []

        def json(self, topic, t, data):
            self.calls.append((topic, t, data))

        def scene_update(self, topic, t, entities, deletions_all=False):
            self.calls.append((topic, t, (list(entities), deletions_all)))

        def log(self, t, level, name, message):
            pass

    def plan(x):
        path = np.array([[x, 0.0, 0.0], [x, 0.01, 0.0]])
        return SimpleNamespace(
            release_time=0.0,
            branch_paths_B=(path + 1, path),
            chosen=1,
            branch_ends=("limit", "goal"),
            length_m=0.01,
            final_presence=np.zeros(0),
            final_d_goal=0.1,
            actions=np.zeros((2, 4, 4)),
        )

    def tick(k, following, new=None, kept=False, local=False):
        return SimpleNamespace(
            tick=k,
            time_s=0.5 * k,
            following=following,
            plan=new,
            kept=kept,
            local=local,
            events=(),
            compute_ms=None,
            status="NONE",
        )

    records = [
        tick(1, None, plan(0.1)),  # computed, released one period later
        tick(2, 1, plan(0.2)),  # plan 2 is set aside when released at tick 3
        tick(3, 1, kept=True),
        tick(4, None, local=True),  # a local move drops the followed plan
        tick(5, 5, plan(0.5)),  # zero latency: followed at once
        tick(6, 5),
    ]
    X_WB = RigidTransform([0.0, 0.0, 1.0])
    log = Log()
    planner = SimpleNamespace(records={r.tick: r for r in records})
    recorder = McapRecorder(
        log, 0.05, X_WB, 0, RigidTransform(), planner, DEFAULT_SCHEMA, None,
        "gallbladder", 0.3, 6.0, 2.0,
    )  # fmt: skip
    for record in records:
        recorder._write_tick(record.time_s, record)
    timing = [data for topic, _, data in log.calls if topic == "/planner/timing"]
    assert [m["followed_plan_tick"] for m in timing] == [None, 1, 1, None, 5, 5]
    scenes = [(t, data) for topic, t, data in log.calls if topic == "/scene/plan"]
    assert [t for t, _ in scenes] == [1.0, 2.0, 2.5]
    assert all(deletions_all for _, (_, deletions_all) in scenes)
    (drawn_1,), (), (drawn_5,) = (entities for _, (entities, _) in scenes)
    # The chosen branch (red) of plans 1 and 5, in W.
    for drawn, x in ((drawn_1, 0.1), (drawn_5, 0.5)):
        chosen = drawn.lines[1]
        colour = [chosen.color.r, chosen.color.g, chosen.color.b]
        assert colour == pytest.approx([0.95, 0.2, 0.15])
        assert [chosen.points[0].x, chosen.points[0].z] == pytest.approx([x, 1.0])
    # The replay draws the same plans from the same times.
    lines = followed_plan_lines(records, X_WB.GetAsMatrix4())
    drawn_times = [t for t, (entities, _) in scenes if entities]
    assert [line["time_s"] for line in lines] == drawn_times


def test_the_recorder_writes_the_handles_share_of_the_wrench_in_P():
    """/probe/wrench gives the probe's and the handle's forces in P: with P
    turned 90 degrees about x_W (y_P = z_W, z_P = -y_W), a force of (1, 2, 3) N
    in W is (1, 3, -2) N in P, and its pressing component -f . z_P is 2 N."""
    from types import SimpleNamespace

    from pydrake.common.value import AbstractValue
    from pydrake.math import RigidTransform, RollPitchYaw

    from sono_drake.control.hybrid_force_position import STATUS_FIELDS, STATUS_INDEX
    from sono_drake.graph.schema import DEFAULT_SCHEMA
    from sono_drake.sim.systems.mcap_recorder import McapRecorder

    class Log:
        closed = False

        def __init__(self):
            self.wrench = []

        def json(self, topic, t, data):
            if topic == "/probe/wrench":
                self.wrench.append(data)

        def __getattr__(self, name):  # poses, transforms, joint states
            return lambda *args, **kwargs: None

    log = Log()
    planner = SimpleNamespace(records={})
    recorder = McapRecorder(
        log, 0.05, RigidTransform(), 0, RigidTransform(), planner, DEFAULT_SCHEMA,
        None, "gallbladder", 0.3, 6.0, 2.0,
    )  # fmt: skip
    context = recorder.CreateDefaultContext()
    X_WP = RigidTransform(RollPitchYaw(np.pi / 2, 0.0, 0.0), [0.1, 0.2, 0.3])
    total = np.array([0.0, 0.0, 0.0, 1.0, 2.0, 3.0])
    handle = np.array([0.0, 0.0, 0.0, 0.5, 0.0, -1.0])
    status = np.zeros(len(STATUS_FIELDS))
    status[STATUS_INDEX["normal_force_measured"]] = 2.25  # the F/T sensor's
    for name, value in (
        ("iiwa_state", np.zeros(14)),
        ("iiwa_torque", np.zeros(7)),
        ("probe_wrench", total),
        ("handle_wrench", handle),
        ("handle_contact", [1.0]),
        ("controller_status", status),
    ):
        recorder.GetInputPort(name).FixValue(context, value)
    recorder.GetInputPort("body_poses").FixValue(context, [X_WP])
    recorder.GetInputPort("probe_pose_desired").FixValue(context, X_WP)
    observation = SimpleNamespace(frame=-1, coupled=True, patch_offset_m=np.nan)
    recorder.GetInputPort("observation").FixValue(
        context, AbstractValue.Make(observation)
    )
    recorder.GetInputPort("planner_state").FixValue(
        context, AbstractValue.Make(SimpleNamespace(tick=0))
    )
    recorder._publish(context)
    (message,) = log.wrench
    assert message["force_n"] == pytest.approx([1.0, 3.0, -2.0])
    assert message["normal_force_n"] == pytest.approx(2.0)
    # What the controller's F/T sensor reported, from its status.
    assert message["normal_force_sensed_n"] == 2.25
    # The handle's (0.5, 0, -1) N in W is (0.5, -1, 0) in P: no pressing part.
    assert message["handle_force_n"] == pytest.approx([0.5, -1.0, 0.0])
    assert message["handle_normal_force_n"] == pytest.approx(0.0)
    assert message["handle_contact"] is True


def test_a_ticks_messages_are_stamped_at_the_tick(default_run):
    """/planner/timing and /planner/status carry the tick's time (plan_time_s),
    not the recorder's next publish after it (one imaging period later)."""
    from sono_drake.logs.mcap_read import read_json_topics

    topics = read_json_topics(
        default_run / "log.mcap", ["/planner/timing", "/planner/status"]
    )
    timing = topics["/planner/timing"]
    assert len(timing) >= 3
    for t, message in timing:
        assert t == pytest.approx(message["plan_time_s"], abs=1e-9)
    tick_times = {round(message["plan_time_s"], 9) for _, message in timing}
    status_times = {round(t, 9) for t, _ in topics["/planner/status"]}
    assert status_times <= tick_times
    # /scene/plan is redrawn exactly when the followed plan changes.
    from sono_drake.logs.mcap_read import read_protobuf_topic

    followed = [m.get("followed_plan_tick") for _, m in timing]  # absent: none
    before = [None] + followed[:-1]
    changes = [
        t for (t, _), f, g in zip(timing, followed, before, strict=True) if f != g
    ]
    scenes = read_protobuf_topic(default_run / "log.mcap", "/scene/plan")
    assert changes and [t for t, _ in scenes] == pytest.approx(changes, abs=1e-9)


def test_the_log_has_torques_goal_distances_and_the_image_frame(default_run):
    from scipy.spatial.transform import Rotation

    from sono_drake.logs.mcap_read import read_json_topics, read_protobuf_topic

    # The default's F/T sensor is ideal: what the controller read is the true
    # pressing force as of its last update, so the two differ only while the
    # force changes within a control period (the approach's impact).
    wrench = [
        m
        for _, m in read_json_topics(default_run / "log.mcap", ["/probe/wrench"])[
            "/probe/wrench"
        ]
    ]
    gap = [abs(m["normal_force_sensed_n"] - m["normal_force_n"]) for m in wrench]
    assert np.median(gap) < 0.01 and max(gap) < 0.5

    joints = read_protobuf_topic(default_run / "log.mcap", "/arm/joint_states")
    efforts = np.array([[j.effort for j in m.joints] for _, m in joints[10:]])
    assert np.abs(efforts).max() > 1.0  # gravity alone needs tens of N m
    observed = read_json_topics(default_run / "log.mcap", ["/anatomy_graph/observed"])
    frames = [m for _, m in observed["/anatomy_graph/observed"]]
    assert any(m["coupled"] for m in frames)
    for m in frames:
        assert ("d_goal" in m) == m["coupled"]  # left out without contact
        assert m.get("d_goal", 0.0) >= 0

    def pose(transform):
        X = np.eye(4)
        q = transform.rotation
        X[:3, :3] = Rotation.from_quat([q.x, q.y, q.z, q.w]).as_matrix()
        X[:3, 3] = [
            transform.translation.x,
            transform.translation.y,
            transform.translation.z,
        ]
        return X

    _, last = read_protobuf_topic(default_run / "log.mcap", "/tf")[-1]
    X = {(t.parent_frame_id, t.child_frame_id): pose(t) for t in last.transforms}
    X_W_image = X["world", "B"] @ X["B", "image"]
    X_WP = X["world", "P"]
    # The image plane is P's x-z plane (depth +y along the beam +z_P), at the
    # skin pose it was sliced at: a few mm from the indented probe origin.
    assert X_W_image[:3, 1] @ X_WP[:3, 2] > np.cos(np.radians(5))
    assert X_W_image[:3, 0] @ X_WP[:3, 0] > np.cos(np.radians(5))
    assert np.linalg.norm(X_W_image[:3, 3] - X_WP[:3, 3]) < 0.015

    # Every image has its own B -> image transform at its own time, next to the
    # probe then (before, /tf carried a frame's transform only from the next
    # publish: the first image's at B's origin).
    tf = read_protobuf_topic(default_run / "log.mcap", "/tf")
    image_at = {}
    for t, message in tf:
        for transform in message.transforms:
            if transform.child_frame_id == "image":
                image_at[round(t, 9)] = pose(transform)
    probe = read_protobuf_topic(default_run / "log.mcap", "/probe/pose")
    probe_t = np.array([t for t, _ in probe])
    images = read_protobuf_topic(default_run / "log.mcap", "/us/sector")
    assert len(images) >= 10
    for t, _ in images:
        X_W_image = X["world", "B"] @ image_at[round(t, 9)]
        _, nearest = probe[int(np.abs(probe_t - t).argmin())]
        p = nearest.pose.position
        assert np.linalg.norm(X_W_image[:3, 3] - [p.x, p.y, p.z]) < 0.015, t


def test_inspect_redraws_the_traces_from_the_log(default_run, tmp_path, capsys):
    from sono_drake.cli import main

    png = tmp_path / "again.png"
    assert main(["inspect", str(default_run / "log.mcap"), "--plot", str(png)]) == 0
    assert png.stat().st_size > 10_000
    assert "/planner/timing" in capsys.readouterr().out


def test_same_seed_gives_identical_traces(setup, phantom_cache):
    scenario = fast_scenario()
    _, a = simulate(setup, scenario, 3.0, phantom_cache)
    _, b = simulate(setup, scenario, 3.0, phantom_cache)
    for name in ("times", "status", "wrench", "state", "planner"):
        np.testing.assert_array_equal(getattr(a, name), getattr(b, name), err_msg=name)


def test_resimulating_from_a_saved_context_repeats_the_run(setup, phantom_cache):
    from pydrake.common import RandomGenerator
    from pydrake.systems.analysis import InitializeParams, Simulator

    from sono_drake.sim.diagram import build_navigation_diagram

    scenario = fast_scenario()
    handles = build_navigation_diagram(scenario, setup, cache_dir=phantom_cache)
    simulator = Simulator(handles.diagram)
    context = simulator.get_mutable_context()
    handles.diagram.SetRandomContext(context, RandomGenerator(scenario.random_seed))
    handles.set_initial_conditions(context)
    simulator.Initialize()
    simulator.AdvanceTo(2.2)  # past the approach: the planner holds a plan
    saved = context.Clone()
    simulator.AdvanceTo(3.2)
    first = context.get_continuous_state_vector().CopyToVector()
    first_discrete = discrete_vectors(context)
    planner_state = handles.planner.loop_state(
        handles.planner.GetMyContextFromRoot(context)
    )

    again = Simulator(handles.diagram, saved)
    # A continued run: the controller's initialization event must not fire again.
    again.Initialize(InitializeParams(suppress_initialization_events=True))
    again.AdvanceTo(3.2)
    replay_context = again.get_context()
    # Every state is discrete (the plant and the loop's systems); continuous: none.
    assert first.size == 0 and len(first_discrete) > 0
    for a, b in zip(discrete_vectors(replay_context), first_discrete, strict=True):
        np.testing.assert_array_equal(a, b)
    replayed = handles.planner.loop_state(
        handles.planner.GetMyContextFromRoot(replay_context)
    )
    assert replayed.tick == planner_state.tick and replayed.mode == planner_state.mode
    np.testing.assert_array_equal(replayed.segment.X_to, planner_state.segment.X_to)


def discrete_vectors(context) -> list[np.ndarray]:
    discrete = context.get_discrete_state()
    return [discrete.get_vector(i).CopyToVector() for i in range(discrete.num_groups())]


class FailingImaginer:
    """An imaginer whose every planning call raises."""

    future = 10

    def start(self, problems, branch_trial):
        raise RuntimeError("imagination failed")


def test_planner_failure_leaves_the_controller_holding_contact(setup, phantom_cache):
    from dataclasses import replace

    from sono_drake.control.hybrid_force_position import STATUS_INDEX, Mode
    from sono_drake.planning.closed_loop import PlannerMode
    from sono_drake.sim.run import true_normal_force

    scenario = fast_scenario()
    failing = replace(setup, imaginer=FailingImaginer())
    handles, traces = simulate(failing, scenario, 5.0, phantom_cache)
    modes = [tuple(PlannerMode)[int(m)] for m in traces.planner[:, 0]]
    assert modes[-1] == PlannerMode.NO_GOAL
    records = handles.planner.records.values()
    assert sum(r.status == "FAILED" for r in records) == 3
    last = traces.times >= traces.times[-1] - 1.0
    assert (traces.status[last, STATUS_INDEX["mode"]] == int(Mode.CONTACT)).all()
    force = true_normal_force(traces, handles)[last]
    assert np.abs(force - scenario.controller.force_target).max() < 1.0


def test_an_aborted_run_leaves_a_readable_log(tmp_path, phantom_cache, monkeypatch):
    from sono_drake.logs.mcap_read import summarize_log
    from sono_drake.sim import navigation

    original = navigation.simulate_navigation

    def abort_midway(handles, scenario, duration=None, progress=False):
        original(handles, scenario, duration=1.0)
        raise KeyboardInterrupt

    monkeypatch.setattr(navigation, "simulate_navigation", abort_midway)
    with pytest.raises(KeyboardInterrupt):
        navigation.run_navigation(
            fast_scenario(), tmp_path, cache_dir=phantom_cache, replay=False
        )
    assert not (tmp_path / "summary.json").exists()
    info = summarize_log(tmp_path / "log.mcap")
    assert info["valid"]
    metadata = {record["name"]: record["data"] for record in info["metadata"]}
    assert metadata["log_end"]["status"] == "aborted"
    counts = {t["topic"]: t["count"] for t in info["topics"]}
    assert counts["/probe/wrench"] >= 20


@pytest.mark.parametrize(
    "latency, ticks_per_action",
    [(-1.0, 2), (0.0, 2), (0.5, 2), (1.0, 4), (2.0, 8)],
)
def test_the_default_duration_gives_every_action_its_latency(latency, ticks_per_action):
    # A plan waits L = latency / period ticks after its inputs; with 1-step plans
    # at h = 1 the plan read while an action executes has no step left at its
    # release, and the next one comes L ticks later: 2 L ticks per action (2.0 s
    # at 0.5 s periods: 8).  Budget 150 (+ 4 spare), 6 s approach, 1 s hold.
    from sono_drake.sim.navigation import default_duration

    scenario = load_scenario(
        NAVIGATION_FILE, "default", f"{{navigation: {{latency: {latency}}}}}"
    )
    nav = scenario.navigation
    assert (nav.budget, nav.planner_period, nav.hold_after_end) == (150, 0.5, 1.0)
    expected = 6.0 + ticks_per_action * 154 * 0.5 + 1.0
    assert default_duration(scenario) == pytest.approx(expected)


def test_scenario_text_overrides_fields():
    scenario = fast_scenario(text="{navigation: {target: pancreas}}")
    assert scenario.navigation.target == "pancreas"
    assert scenario.patient.spacing_mm == 3.0
    assert scenario.phantom.yaw_deg == -90.0  # kept from the file
    with pytest.raises(ValueError, match="unknown field"):
        load_scenario(NAVIGATION_FILE, "default", "{navigation: {targte: x}}")


@pytest.mark.parametrize(
    "name, value, bad",
    [
        ("persist_actions", 0, -2),
        ("persist_fallback_actions", 7, -2),
        ("evidence_tau_scale", 1.5, -0.5),
        ("local_tau_scale", 0.0, 11.0),
        ("local_late_actions", 0, -2),
    ],
)
def test_the_scenario_sets_the_planners_overrides(name, value, bad):
    from sono_drake.planning.planner import PlannerConfig
    from sono_drake.sim.navigation import planner_config_for

    default = planner_config_for(fast_scenario())
    assert getattr(default, name) == getattr(PlannerConfig(), name)
    if name in ("persist_actions", "local_late_actions"):
        assert getattr(default, name) > 0  # on by default
    changed = planner_config_for(
        fast_scenario(text=f"{{navigation: {{{name}: {value}}}}}")
    )
    assert getattr(changed, name) == value
    assert replace(changed, **{name: getattr(default, name)}) == default
    with pytest.raises(ValueError, match=name):
        fast_scenario(text=f"{{navigation: {{{name}: {bad}}}}}")


def test_the_retrieval_prior_comes_from_the_checkpoints_bank(
    setup, phantom_cache, tmp_path
):
    from sono_drake.planning.prior_bank import BANK_FILE, PriorBank, PriorBankConfig
    from sono_drake.sim.navigation import NavigationError, prepare_navigation

    assert fast_scenario().navigation.prior == "atlas"
    with pytest.raises(ValueError, match="prior"):
        fast_scenario(text="{navigation: {prior: nearest}}")
    folder = tmp_path / "checkpoint"
    folder.mkdir()
    for item in setup.checkpoint_dir.iterdir():
        if item.name != BANK_FILE:
            (folder / item.name).symlink_to(item)

    def prepared(mode):
        text = f"{{navigation: {{checkpoint: '{folder}', prior: {mode}}}}}"
        return prepare_navigation(
            fast_scenario(text=text), cache_dir=phantom_cache, volume=setup.volume
        )

    with pytest.raises(NavigationError, match="scripts/prior_bank.py"):
        prepared("retrieval")
    # Without a bank "auto" keeps the atlas prior, and says so.
    kept = prepared("auto")
    assert kept.prior_source == "atlas (no prior bank)"
    atlas = prepared("atlas").patient.prior_C
    np.testing.assert_array_equal(kept.patient.prior_C, atlas)
    # A bank of the patient's own goal graphs, seen at a known place beyond the
    # switch distance from the atlas prior: "auto" and "retrieval" take it.
    goals = setup.patient.goals
    place = atlas + np.array([0.0, 0.0, 0.15])
    PriorBank(
        goals, np.tile(place, (len(goals), 1)), PriorBankConfig(neighbours=2)
    ).save(folder / BANK_FILE)
    for mode in ("retrieval", "auto"):
        retrieved = prepared(mode)
        assert retrieved.prior_source == "retrieval"
        np.testing.assert_allclose(retrieved.patient.prior_C, place)


def test_the_start_posture_leaves_the_probe_room_to_turn(setup, phantom_cache):
    from dataclasses import replace

    from pydrake.math import RigidTransform
    from pydrake.systems.framework import DiagramBuilder

    from sono_drake.imaging.poses import rotation_matrix_from_vector
    from sono_drake.sim.diagram import (
        START_JOINT_MARGIN,
        _reachable_start,
        _twist_range,
        build_controlled_station,
        expected_twist,
        twist_room,
        twist_slack,
    )

    controlled = build_controlled_station(
        DiagramBuilder(), fast_scenario(), cache_dir=phantom_cache, volume=setup.volume
    )
    X_WB = controlled.station.X_WB.GetAsMatrix4()
    first = fast_scenario(text="{navigation: {start_posture: first}}")
    roomiest = fast_scenario(text="{navigation: {start_posture: roomiest}}")
    hover = first.scan_path.hover_height
    chosen = {}
    for scenario in (first, roomiest, fast_scenario()):
        X_BP, q = _reachable_start(controlled, scenario, setup)
        chosen[scenario.navigation.start_posture] = X_BP, q
        # The probe hovers above the start pose, clear of every joint limit.
        X_WP = X_WB @ X_BP
        X_WP[:3, 3] -= hover * X_WP[:3, 2]
        X = controlled.probe_pose_W(q)
        assert np.linalg.norm(X[:3, 3] - X_WP[:3, 3]) < 1e-3
        assert controlled.joint_margin(q) >= START_JOINT_MARGIN
        if scenario is first:
            # The earlier rule: the IK's first posture for the first reachable start.
            np.testing.assert_array_equal(
                q,
                controlled.solve_configuration(
                    RigidTransform(X_WP), scenario.robot.posture_seed
                ),
            )
    # The roomiest posture turns the probe at least 45 deg either way, and no less
    # than the first posture does from the same start.
    X_first, q_first = chosen["first"]
    X_BP, q = chosen["roomiest"]
    assert twist_room(controlled, q) >= np.deg2rad(45.0) - 1e-9
    if np.allclose(X_BP, X_first):
        assert twist_room(controlled, q) >= twist_room(controlled, q_first) - 1e-9
    # The default starts from the same pose, in a posture with no less room
    # around the twist the array prior expects.
    assert setup.patient.array_prior_C is not None  # the shipped checkpoint's
    X_prior, q_prior = chosen["twist_prior"]
    np.testing.assert_array_equal(X_prior, X_BP)
    expected = expected_twist(setup.patient, X_BP)
    assert twist_slack(controlled, q_prior, expected) >= (
        twist_slack(controlled, q, expected) - 1e-9
    )
    # A prior 150 deg toward the roomiest posture's tighter side, where it cannot
    # turn that far (asserted below: its slack is negative): the default starts
    # in another posture that can.
    low, high = _twist_range(controlled, q)
    toward = -1.0 if -low < high else 1.0
    d_B = X_BP[:3, :3] @ rotation_matrix_from_vector([0, 0, toward * np.radians(150)])
    d_C = setup.patient.scene.X_CB[:3, :3] @ d_B[:, 0]
    turned = replace(setup, patient=replace(setup.patient, array_prior_C=d_C))
    X_turned, q_turned = _reachable_start(controlled, fast_scenario(), turned)
    np.testing.assert_array_equal(X_turned, X_BP)  # the same start
    expected = expected_twist(turned.patient, X_BP)
    assert expected == pytest.approx(toward * np.radians(150))
    assert twist_slack(controlled, q, expected) < 0  # the roomiest cannot
    assert twist_slack(controlled, q_turned, expected) > 0  # the chosen one can
    assert controlled.joint_margin(q_turned) >= START_JOINT_MARGIN


def test_periods_must_be_multiples_of_the_plant_step():
    # 30 Hz: 33.3 ms, not a whole number of 2 ms steps (1 s is 30 frames).
    with pytest.raises(ValueError, match="exact multiple"):
        load_scenario(
            NAVIGATION_FILE,
            "default",
            "{navigation: {imaging_rate_hz: 30, planner_period: 1.0}}",
        )
    # 0.503 s is neither a whole number of steps nor of 50 ms frames.
    with pytest.raises(ValueError, match="whole number of imaging periods"):
        load_scenario(
            NAVIGATION_FILE, "default", "{navigation: {planner_period: 0.503}}"
        )


def test_a_biased_sensor_reads_its_bias_below_the_true_force(setup, phantom_cache):
    """The controller holds the biased reading at its target, so the true force
    sits one bias above it; the summary gives both."""
    from sono_drake.sim.navigation import summarize_navigation

    scenario = fast_scenario(
        text="{force_torque_sensor: {force_bias: [0.0, 0.0, 0.3]}}"
    )
    handles, traces = simulate(setup, scenario, 4.0, phantom_cache)
    force = summarize_navigation(traces, handles, setup, scenario)["force"]
    assert force["scanning_s"] > 1.0
    assert force["scanning_mean_n"] - force["sensed_scanning_mean_n"] == (
        pytest.approx(0.3, abs=0.03)
    )
    assert force["sensed_scanning_mean_n"] == pytest.approx(6.0, abs=0.1)
