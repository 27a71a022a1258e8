"""The one report writer every report uses: a folder with ``report.md``, ``metrics.json`` and figures.

``report.md`` starts with the title and the command that regenerates it (:func:`report_header`);
``metrics.json`` is the result without its private ``_`` keys, indented, keys sorted
(:func:`write_metrics`); figures are PNGs at 110 dpi drawn with matplotlib's Agg backend
(:func:`pyplot`, :func:`save_figure`), named after their key in :func:`report_folder`'s paths.
"""

from __future__ import annotations

import json
from pathlib import Path
from typing import Any, Mapping, Sequence

__all__ = ["report_folder", "public", "write_metrics", "report_header", "write_markdown", "pyplot", "save_figure"]

DPI = 110


def report_folder(out_dir: str | Path, *figures: str) -> dict[str, Path]:
    """Create ``out_dir``; paths of ``report`` (report.md), ``metrics`` (metrics.json) and each figure
    (``<name>.png``)."""
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    return {"report": out / "report.md", "metrics": out / "metrics.json"} | {f: out / f"{f}.png" for f in figures}


def public(result: Mapping[str, Any]) -> dict[str, Any]:
    """``result`` without its private keys (those starting with ``_``: arrays kept for plots)."""
    return {k: v for k, v in result.items() if not k.startswith("_")}


def write_metrics(path: Path, result: Mapping[str, Any], *, private: bool = False, default: Any = None) -> dict[str, Any]:
    """Write ``result`` (its :func:`public` part unless ``private``) as JSON; returns what was written."""
    data = dict(result) if private else public(result)
    path.write_text(json.dumps(data, indent=2, sort_keys=True, default=default) + "\n")
    return data


def report_header(title: str, command: str = "") -> list[str]:
    """The first lines of a report: ``# title`` and, when given, the command that regenerates it."""
    lines = [f"# {title}", ""]
    if command:
        lines += ["Regenerate with:", "", "```bash", command, "```", ""]
    return lines


def write_markdown(path: Path, lines: Sequence[str]) -> None:
    """Write the report's lines, one per line, ending with a newline."""
    path.write_text("\n".join(lines) + "\n")


def pyplot() -> Any:
    """``matplotlib.pyplot`` on the non-interactive Agg backend (no display needed)."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    return plt


def save_figure(fig: Any, path: Path) -> None:
    """Lay out, save (PNG, :data:`DPI`) and close a figure."""
    import matplotlib.pyplot as plt

    fig.tight_layout()
    fig.savefig(path, dpi=DPI)
    plt.close(fig)
