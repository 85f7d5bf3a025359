"""Command-line options shared by several `ivf` commands (one definition each)."""
from __future__ import annotations

import argparse


def add_set_argument(parser: argparse.ArgumentParser) -> None:
    """`--set NAME=VALUE` (repeatable): network-config overrides, see ivf.models.settings."""
    parser.add_argument("--set", dest="settings", action="append", default=[], metavar="NAME=VALUE",
                        help="network config override, repeatable: e.g. --set fusion=4 --set input_mode=degraded "
                             "--set peaks=2 --set phase2_start=5 --set corr.backbone=convnext_atto; "
                             "with several models, "
                             "MODEL:NAME=VALUE sets one model only; NAME=VALUE never sets SGBM, "
                             "sgbm:NAME=VALUE does (e.g. sgbm:num_disparities=192)")


def fmt_number(value: float | None, digits: int) -> str:
    """A metric for a console line: `digits` decimals, "-" when it could not be computed (None)."""
    return "-" if value is None else f"{value:.{digits}f}"
