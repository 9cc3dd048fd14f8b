"""replay.html: frame sampling, a self-contained static Meshcat file holding the
recorded animation, the station's meshes and the polylines; the Meshcat server is
gone afterwards; (slow) headless Chromium draws the arm and the phantom."""

from __future__ import annotations

import base64
import colorsys
import re
import socket
import struct
import subprocess
from pathlib import Path

import numpy as np
import pytest

from sono_drake.sim import replay
from sono_drake.sim.replay import (
    MAX_FRAMES,
    interpolate_joint_angles,
    replay_frame_times,
    write_replay_html,
)
from sono_drake.sim.scenario import DIAGRAMS_DIR, MODELS_DIR, load_scenario
from sono_drake.sim.station import PHANTOM_VISUAL_RGBA

CHROMIUM = Path("/usr/bin/chromium")
# A short synthetic run: 1 s sampled every 0.2 s, shown at 10 frames/s.
TIMES = np.linspace(0.0, 1.0, 6)
FRAME_RATE = 10.0
POSTURE = np.array([0.0, 0.5, 0.0, -1.5, 0.0, 1.1, 0.0])
LINE_POINTS_W = np.array([[0.45, -0.05, 0.25], [0.55, 0.05, 0.25], [0.6, 0.1, 0.3]])


def _swing(times: np.ndarray) -> np.ndarray:
    """(N, 7): the scan posture with joints 1 and 7 turning 0.3 rad/s."""
    q = np.tile(POSTURE, (len(times), 1))
    q[:, 0] += 0.3 * times
    q[:, 6] += 0.3 * times
    return q


@pytest.fixture(scope="module")
def replay_file(tmp_path_factory, elliptic_volume, phantom_cache):
    """replay.html of the scan scenario's station on the small elliptic phantom,
    and the ports of every Meshcat server it started."""
    scenario = load_scenario(DIAGRAMS_DIR / "scan.yaml", "scan")
    ports = []

    class PortRecordingMeshcat(replay.Meshcat):
        def __init__(self, *args, **kwargs):
            super().__init__(*args, **kwargs)
            ports.append(self.port())

    out = tmp_path_factory.mktemp("replay") / "replay.html"
    with pytest.MonkeyPatch.context() as patch:
        patch.setattr(replay, "Meshcat", PortRecordingMeshcat)
        written = write_replay_html(
            scenario,
            TIMES,
            _swing(TIMES),
            out,
            polylines_W=[
                {
                    "points": LINE_POINTS_W,
                    "rgba": (0.0, 1.0, 0.0, 1.0),
                    "time_s": 0.5,
                    "name": "planned",
                    "width": 3.0,
                },
                {
                    "points": LINE_POINTS_W + 0.01,
                    "time_s": 0.2,
                    "until_s": 0.6,
                    "name": "superseded",
                },
            ],
            frame_rate=FRAME_RATE,
            volume=elliptic_volume,
            cache_dir=phantom_cache,
        )
    return written, ports


def _commands(html: str) -> list[bytes]:
    """The msgpack-encoded viewer commands the static page replays on load."""
    payloads = re.findall(
        r"data:application/octet-binary;base64,([A-Za-z0-9+/=]+)", html
    )
    return [base64.b64decode(p) for p in payloads]


def _msgpack_str(text: str) -> bytes:
    """msgpack's encoding of a short string (fixstr or str8)."""
    data = text.encode()
    head = bytes([0xA0 | len(data)]) if len(data) < 32 else bytes([0xD9, len(data)])
    return head + data


# ---- frame sampling ------------------------------------------------------------------
def test_frames_follow_the_frame_rate_over_the_run():
    frames, rate = replay_frame_times(np.array([1.0, 1.7, 3.0]), 20.0)
    assert rate == 20.0
    np.testing.assert_allclose(frames, 1.0 + np.arange(41) / 20.0, atol=1e-12)


def test_a_long_run_is_bounded_to_max_frames():
    frames, rate = replay_frame_times(np.array([0.0, 300.0]), 20.0)
    assert len(frames) == MAX_FRAMES
    assert rate == pytest.approx((MAX_FRAMES - 1) / 300.0)
    assert frames[0] == 0.0 and frames[-1] == pytest.approx(300.0)


def test_joint_angles_are_interpolated_linearly_between_samples():
    times = np.array([0.0, 1.0, 3.0])
    q = np.array([[0.0, 1.0], [1.0, 1.0], [3.0, -1.0]])
    frames = np.array([-1.0, 0.5, 2.0, 4.0])
    expected = np.array([[0.0, 1.0], [0.5, 1.0], [2.0, 0.0], [3.0, -1.0]])
    np.testing.assert_allclose(interpolate_joint_angles(times, q, frames), expected)


def test_bad_inputs_raise_before_anything_is_built(tmp_path):
    scenario = load_scenario(DIAGRAMS_DIR / "scan.yaml", "scan")
    out = tmp_path / "replay.html"
    with pytest.raises(ValueError, match="q must be"):
        write_replay_html(scenario, TIMES, np.zeros((len(TIMES), 6)), out)
    line = {"points": LINE_POINTS_W, "name": "same"}
    with pytest.raises(ValueError, match="unique"):
        write_replay_html(scenario, TIMES, _swing(TIMES), out, [line, line])
    late = {"points": LINE_POINTS_W, "name": "late", "time_s": 0.5, "until_s": 0.5}
    with pytest.raises(ValueError, match="until_s must come after"):
        write_replay_html(scenario, TIMES, _swing(TIMES), out, [late])
    with pytest.raises(ValueError, match="frame_rate"):
        write_replay_html(scenario, TIMES, _swing(TIMES), out, frame_rate=0.0)
    assert not out.exists()


# ---- the HTML file -------------------------------------------------------------------
def test_replay_is_one_self_contained_html_file(replay_file):
    path, _ = replay_file
    html = path.read_text()
    assert html.lstrip().lower().startswith(("<!doctype html", "<html"))
    # Every script is inline and no style sheet or script comes from a server.
    assert not re.search(r"<script[^>]*\bsrc\s*=", html, re.IGNORECASE)
    assert not re.search(r"<link[^>]*href\s*=\s*[\"']?https?:", html, re.IGNORECASE)
    assert not re.search(r"\bimport\b[^;\n]*[\"']https?://", html)
    assert not list(path.parent.glob(".*"))  # no temporary file left behind


def test_replay_holds_the_recorded_arm_animation(replay_file):
    path, _ = replay_file
    commands = _commands(path.read_text())
    animations = [c for c in commands if _msgpack_str("set_animation") in c]
    assert len(animations) == 1
    animation = animations[0]
    # Recorded at the requested rate (msgpack float64), for every arm link.
    assert _msgpack_str("fps") + b"\xcb" + struct.pack(">d", FRAME_RATE) in animation
    for link in range(8):
        assert f"/drake/visualizer/iiwa/iiwa_link_{link}".encode() in animation
    assert _msgpack_str(".quaternion") in animation
    # 1 s at 10 frames/s: keys at frames 0..10 (msgpack positive fixints), no 11.
    key = _msgpack_str("time")
    assert all(key + bytes([k]) in animation for k in range(11))
    assert key + bytes([11]) not in animation


def test_replay_draws_the_phantom_obj_visual_and_the_probe(replay_file):
    path, _ = replay_file
    objects = [c for c in _commands(path.read_text()) if b"set_object" in c]
    paths = b"\n".join(objects)
    assert b"/drake/visualizer/phantom/phantom_body/phantom/phantom_visual" in paths
    assert b"/drake/visualizer/probe/probe/probe/face_visual" in paths
    phantom = next(c for c in objects if b"phantom_visual" in c)
    assert len(phantom) > 5000  # the mesh itself is inlined


def test_polylines_are_drawn_under_plan_and_appear_at_their_time(replay_file):
    path, _ = replay_file
    commands = _commands(path.read_text())
    line = next(c for c in commands if _msgpack_str("/plan/planned") in c)
    assert _msgpack_str("set_object") in line
    animation = next(c for c in commands if _msgpack_str("set_animation") in c)
    assert _msgpack_str("/plan/planned") in animation
    assert _msgpack_str("/plan/superseded") in animation
    assert _msgpack_str(".visible") in animation


def test_a_line_is_visible_from_its_time_until_its_end():
    keys = replay.visibility_keys
    # Shown throughout: no keys; from 0.5 s: hidden, then shown.
    assert keys(-np.inf, np.inf, 0.0, 1.0) == []
    assert keys(0.5, np.inf, 0.0, 1.0) == [(0.0, False), (0.5, True)]
    # From 0.2 s until 0.6 s, and from the start until 0.6 s.
    assert keys(0.2, 0.6, 0.0, 1.0) == [(0.0, False), (0.2, True), (0.6, False)]
    assert keys(-np.inf, 0.6, 0.0, 1.0) == [(0.0, True), (0.6, False)]
    # Gone before the first frame; due after the last frame: shown on it.
    assert keys(-1.0, -0.5, 0.0, 1.0) == [(0.0, False)]
    assert keys(3.0, 4.0, 0.0, 1.0) == [(0.0, False), (1.0, True)]


def test_the_meshcat_server_is_closed_afterwards(replay_file):
    _, ports = replay_file
    assert len(ports) == 1
    with socket.socket() as probe:
        assert probe.connect_ex(("localhost", ports[0])) != 0


# ---- headless Chromium (slow) --------------------------------------------------------
def _screenshot(html: Path, png: Path) -> np.ndarray:
    """Render ``html`` in headless Chromium (software WebGL); (H, W, 3) uint8.

    --virtual-time-budget hung about half the time here (Chromium 150, Debian 12);
    --timeout, which shoots once the page has loaded (a few seconds), never did.
    """
    from PIL import Image

    command = [
        str(CHROMIUM),
        "--headless=new",
        "--disable-gpu",
        "--no-sandbox",
        "--enable-unsafe-swiftshader",
        "--use-angle=swiftshader",
        "--hide-scrollbars",
        f"--user-data-dir={png.parent / 'chromium-profile'}",
        f"--screenshot={png}",
        "--window-size=1200,900",
        "--timeout=20000",
        html.resolve().as_uri(),
    ]
    subprocess.run(command, capture_output=True, timeout=180, check=True)
    return np.asarray(Image.open(png).convert("RGB"))


def _fraction_like(image: np.ndarray, rgba, hue_tol_deg=12.0, sat_tol=0.15) -> float:
    """Fraction of the pixels whose hue and saturation are those of ``rgba`` (the
    shading changes a surface's brightness, barely its hue and saturation)."""
    hue, sat, _ = colorsys.rgb_to_hsv(*rgba[:3])
    rgb = image.astype(float) / 255.0
    top, bottom = rgb.max(axis=2), rgb.min(axis=2)
    chroma = top - bottom
    r, g, b = rgb[..., 0], rgb[..., 1], rgb[..., 2]
    safe = np.where(chroma > 0, chroma, 1.0)
    pixel_hue = (
        np.select(
            [top == r, top == g],
            [((g - b) / safe) % 6, (b - r) / safe + 2],
            (r - g) / safe + 4,
        )
        / 6.0
    )
    pixel_sat = np.where(top > 0, chroma / np.where(top > 0, top, 1.0), 0.0)
    hue_gap = np.abs((pixel_hue - hue + 0.5) % 1.0 - 0.5) * 360.0
    like = (hue_gap <= hue_tol_deg) & (np.abs(pixel_sat - sat) <= sat_tol)
    return float(np.mean(like & (top > 0.25) & (chroma > 0.02)))


def _arm_orange() -> tuple[float, ...]:
    """The iiwa's orange link colour, read from its SDF."""
    sdf = (MODELS_DIR / "iiwa7" / "iiwa7.sdf").read_text()
    colours = {
        tuple(float(v) for v in text.split())
        for text in re.findall(r"<diffuse>([^<]+)</diffuse>", sdf)
    }
    (orange,) = [c for c in colours if c[0] - c[2] > 0.5]
    return orange


@pytest.mark.slow
@pytest.mark.skipif(not CHROMIUM.exists(), reason=f"needs {CHROMIUM} (apt chromium)")
def test_chromium_renders_the_arm_and_the_phantom(replay_file, tmp_path):
    from pydrake.geometry import Meshcat, MeshcatParams

    path, _ = replay_file
    image = _screenshot(path, tmp_path / "replay.png")
    # The control: an empty Meshcat scene (background and grid only).
    empty = tmp_path / "empty.html"
    empty.write_text(Meshcat(MeshcatParams(host="localhost")).StaticHtml())
    control = _screenshot(empty, tmp_path / "empty.png")
    print(f"screenshots: {tmp_path / 'replay.png'}, {tmp_path / 'empty.png'}")

    assert image.shape == (900, 1200, 3)
    assert image.std() > 10.0  # not blank
    orange, skin = _arm_orange(), PHANTOM_VISUAL_RGBA
    assert _fraction_like(control, orange) < 1e-4
    assert _fraction_like(control, skin) < 1e-4
    # Meaningful areas: the arm fills a few percent of the picture, the small
    # test phantom a few tenths of a percent.
    assert _fraction_like(image, orange) > 0.005
    assert _fraction_like(image, skin) > 0.001


def test_a_navigation_run_s_replay_uses_the_run_s_cache(monkeypatch, tmp_path):
    """The replay rebuilt the station from the default cache, not --cache-dir:
    a read-only home cache failed a finished trial before its summary."""
    from types import SimpleNamespace

    from sono_drake.sim import navigation

    seen = {}

    def fake_write(scenario, times, q, out_path, **kwargs):
        seen.update(kwargs)
        return out_path

    monkeypatch.setattr(replay, "write_replay_html", fake_write)
    handles = SimpleNamespace(
        planner=SimpleNamespace(records={}),
        station=SimpleNamespace(X_WB=SimpleNamespace(GetAsMatrix4=lambda: np.eye(4))),
    )
    traces = SimpleNamespace(times=TIMES, state=np.zeros((len(TIMES), 14)))
    setup = SimpleNamespace(volume="the run's volume")
    name = navigation._write_replay(
        "scenario", traces, handles, setup, tmp_path, tmp_path / "cache"
    )
    assert name == "replay.html"
    assert seen["cache_dir"] == tmp_path / "cache"
    assert seen["volume"] == "the run's volume"
