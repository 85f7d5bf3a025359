"""Bundled example pairs: `assets/samples/<scene>/` in the shared scene layout (left.png, right.png, disp.npy,
calib.json, SOURCE.md with dataset, citation and licence)."""
from __future__ import annotations

import re
from dataclasses import dataclass
from pathlib import Path

SAMPLES_DIR = Path(__file__).resolve().parents[1] / "assets" / "samples"
# The demo pair first (the one `make demo` uses: colour, dense GT, full calibration), then the others.
PREFERRED = ("tartanair_oldtown_001116", "kitti2015_000005", "eth3d_terrace_2s", "eth3d_playground_1l")


@dataclass(frozen=True)
class Sample:
    """One bundled pair. title: short display name; licence / citation: from SOURCE.md ('' when absent)."""

    name: str
    path: Path
    title: str
    licence: str
    citation: str
    has_gt: bool
    has_calib: bool

    @property
    def left(self) -> Path:
        return self.path / "left.png"

    @property
    def right(self) -> Path:
        return self.path / "right.png"

    @property
    def caption(self) -> str:
        extras = [x for x, ok in (("GT", self.has_gt), ("calib", self.has_calib)) if ok]
        return f"{self.title}" + (f" ({', '.join(extras)})" if extras else "")


def _field(text: str, key: str) -> str:
    """Value of a '- Key: value' line of SOURCE.md (key matched case-insensitively, first word)."""
    m = re.search(rf"^\s*[-*]\s*{key}[^:]*:\s*(.+)$", text, flags=re.IGNORECASE | re.MULTILINE)
    return m.group(1).strip() if m else ""


def discover(root: str | Path | None = None) -> list[Sample]:
    """Scenes under `root` (default assets/samples) that hold left.png and right.png, demo pair first."""
    root = Path(root) if root is not None else SAMPLES_DIR
    if not root.is_dir():
        return []
    out = []
    for d in sorted(p for p in root.iterdir() if (p / "left.png").is_file() and (p / "right.png").is_file()):
        src = (d / "SOURCE.md").read_text(errors="replace") if (d / "SOURCE.md").is_file() else ""
        title = _field(src, "Dataset") or d.name
        title = f"{d.name} — {title.split('(')[0].strip()}" if title != d.name else d.name
        out.append(Sample(name=d.name, path=d, title=title, licence=_field(src, "Licen"),
                          citation=_field(src, "Citation"), has_gt=(d / "disp.npy").is_file(),
                          has_calib=(d / "calib.json").is_file()))
    rank = {n: i for i, n in enumerate(PREFERRED)}
    return sorted(out, key=lambda s: (rank.get(s.name, len(rank)), s.name))


def default_sample(samples: list[Sample]) -> Sample | None:
    """The demo pair (first after sorting by PREFERRED), or None when nothing is bundled."""
    return samples[0] if samples else None


def by_name(samples: list[Sample], name: str) -> Sample:
    """The sample called `name`; UserError when it is not bundled."""
    from ivf.errors import UserError

    for s in samples:
        if s.name == name:
            return s
    raise UserError(f"no bundled pair named {name!r}: choose one of {', '.join(s.name for s in samples) or '(none)'}")
