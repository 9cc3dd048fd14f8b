"""SensingConfig: the one description of how a scene graph is sensed.

A scene graph depends on three things: the probe (face radius, sector, depth, image
grid, footprint), the graph schema (nodes, predicates, relation triplets) and the
extraction thresholds.  ``SensingConfig`` holds all three.  The dataset build takes
one, writes it into manifest.json exactly as used, and every later consumer (the
world model's checkpoint, the navigation environment, the Drake observer, `view`)
builds its extractor from it (``SensingConfig.extractor()``).  Loading data or a
checkpoint made with a different sensing config fails with one clear line
(``check_same_sensing``): graphs sensed differently are different data.
"""

from __future__ import annotations

from dataclasses import dataclass, field

from sono_drake.errors import SonoDrakeError
from sono_drake.graph.extract import ExtractionConfig, GraphExtractor
from sono_drake.graph.schema import GraphSchema
from sono_drake.imaging.probe import ConvexProbe


class SensingMismatchError(SonoDrakeError):
    """Two artefacts were sensed with different probe / schema / extraction."""


@dataclass(frozen=True)
class SensingConfig:
    """Probe + graph schema + extraction thresholds (see module docstring)."""

    probe: ConvexProbe = field(default_factory=ConvexProbe)
    schema: GraphSchema = field(default_factory=GraphSchema)
    extraction: ExtractionConfig = field(default_factory=ExtractionConfig)

    def extractor(self) -> GraphExtractor:
        """The graph extractor this config describes."""
        return GraphExtractor(self.schema, self.probe, self.extraction)

    def to_dict(self) -> dict:
        return {
            "probe": self.probe.to_dict(),
            "schema": self.schema.to_dict(),
            "extraction": self.extraction.to_dict(),
        }

    @classmethod
    def from_dict(cls, data: dict) -> SensingConfig:
        """Inverse of ``to_dict``; a malformed dict raises SensingMismatchError."""
        try:
            return cls(
                probe=ConvexProbe.from_dict(data["probe"]),
                schema=GraphSchema.from_dict(data["schema"]),
                extraction=ExtractionConfig(**data["extraction"]),
            )
        except (KeyError, TypeError, ValueError) as error:
            raise SensingMismatchError(f"malformed sensing config: {error}") from None


def sensing_differences(a: SensingConfig, b: SensingConfig) -> list[str]:
    """Human-readable differences ("probe.depth_m: 0.16 vs 0.12"), empty if equal."""
    differences = []
    left, right = a.to_dict(), b.to_dict()
    for part in ("probe", "schema", "extraction"):
        for key in sorted(set(left[part]) | set(right[part])):
            x, y = left[part].get(key), right[part].get(key)
            if x != y:
                shown = (
                    (f"{len(x)} entries", f"{len(y)} entries")
                    if isinstance(x, list) and isinstance(y, list) and len(x) > 6
                    else (x, y)
                )
                differences.append(f"{part}.{key}: {shown[0]} vs {shown[1]}")
    return differences


def check_same_sensing(
    expected: SensingConfig, found: SensingConfig, what: str, against: str
) -> None:
    """Raise SensingMismatchError (one line) unless the two configs are equal."""
    differences = sensing_differences(expected, found)
    if differences:
        more = f" (+{len(differences) - 2} more)" if len(differences) > 2 else ""
        raise SensingMismatchError(
            f"{what} was sensed differently from {against}: "
            + "; ".join(differences[:2])
            + more
        )


def load_sensing(path) -> SensingConfig:
    """The sensing config recorded by a dataset (manifest.json) or a checkpoint
    (model.json): the file itself or the folder holding it."""
    import json
    from pathlib import Path

    path = Path(path)
    candidates = (
        [path] if path.is_file() else [path / "manifest.json", path / "model.json"]
    )
    for candidate in candidates:
        if candidate.is_file():
            try:
                data = json.loads(candidate.read_text())
            except (OSError, UnicodeDecodeError, json.JSONDecodeError) as error:
                raise SensingMismatchError(
                    f"{candidate}: unreadable ({error})"
                ) from None
            if not isinstance(data, dict) or "sensing" not in data:
                raise SensingMismatchError(f"{candidate}: records no sensing config")
            return SensingConfig.from_dict(data["sensing"])
    raise SensingMismatchError(
        f"{path}: neither a dataset (manifest.json) nor a checkpoint (model.json)"
    )
