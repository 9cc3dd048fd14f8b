"""Fixtures of the Drake station tests: a small analytic phantom, a session-wide
phantom mesh cache, the default synthetic patient's volume."""

from __future__ import annotations

import numpy as np
import pytest
from pydrake.multibody.parsing import Parser
from pydrake.multibody.plant import MultibodyPlant

from sono_drake.anatomy.label_volume import LabelVolume
from sono_drake.sim.scenario import MODELS_DIR

# Semi-axes (m) of the small elliptic-cylinder body: x (left-right), y (AP); its
# length along z (cranio-caudal), and the voxel size of its label grid.
ELLIPSE_A, ELLIPSE_B, ELLIPSE_LENGTH, ELLIPSE_SPACING = 0.07, 0.045, 0.09, 0.003


def elliptic_cylinder_volume(
    a: float = ELLIPSE_A,
    b: float = ELLIPSE_B,
    length: float = ELLIPSE_LENGTH,
    spacing: float = ELLIPSE_SPACING,
) -> LabelVolume:
    """Body = {(x/a)^2 + (y/b)^2 <= 1, |z| <= length/2}, centred on B's origin."""
    half = np.array([a, b, length / 2]) + 2 * spacing
    counts = np.ceil(2 * half / spacing).astype(int) + 1
    origin = -0.5 * spacing * (counts - 1)
    axes = [origin[k] + spacing * np.arange(counts[k]) for k in range(3)]
    X, Y, Z = np.meshgrid(*axes, indexing="ij")
    body = ((X / a) ** 2 + (Y / b) ** 2 <= 1.0) & (np.abs(Z) <= length / 2)
    affine = np.diag([spacing, spacing, spacing, 1.0])
    affine[:3, 3] = origin
    return LabelVolume(
        labels=np.zeros(body.shape, dtype=np.uint8),
        affine=affine,
        node_names=("liver",),
        body=body,
        meta={"source": "test:elliptic_cylinder"},
    )


@pytest.fixture(scope="session")
def elliptic_volume() -> LabelVolume:
    return elliptic_cylinder_volume()


@pytest.fixture(scope="session")
def phantom_cache(tmp_path_factory):
    return tmp_path_factory.mktemp("phantom_cache")


@pytest.fixture(scope="session")
def default_volume(synthetic_patient) -> LabelVolume:
    """The default synthetic phantom's volume (cohort seed 0, patient 0, 1.5 mm)."""
    return synthetic_patient.volume


def reference_arm_plant() -> MultibodyPlant:
    """Arm + probe assembled here from the model files, not by sim/station.py."""
    plant = MultibodyPlant(0.0)
    add_reference_arm(plant)
    plant.Finalize()
    return plant


def add_reference_arm(plant: MultibodyPlant):
    """Add the iiwa7 and the probe welded to its flange; returns (iiwa, probe)."""
    parser = Parser(plant)
    parser.package_map().AddPackageXml(str(MODELS_DIR / "package.xml"))
    (iiwa,) = parser.AddModels(url="package://sono_drake/iiwa7/iiwa7.sdf")
    (probe,) = parser.AddModels(url="package://sono_drake/probe/convex_probe.sdf")
    plant.WeldFrames(plant.world_frame(), plant.GetFrameByName("iiwa_link_0", iiwa))
    plant.WeldFrames(
        plant.GetFrameByName("iiwa_flange", iiwa), plant.GetFrameByName("probe", probe)
    )
    return iiwa, probe
