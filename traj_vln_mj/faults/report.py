"""The fault suite's outputs: the table on stdout, ``faults.json``, ``faults.md``, ``faults.png``.

``faults.json``: ``{controller, controller_config, plant, passed, scenarios: [{name, episodes,
sr, ne_m, turn_error_deg_max, waypoint_error_m_mean, tracking_error_m_mean, stalls, falls, passed,
thresholds, misses, reason}]}`` (``passed`` null: skipped on this plant, ``reason`` says why; the
suite passes when no scenario failed). ``faults.png``: one bar per scenario (NE, m), green
passed, red failed, grey skipped; drawn with matplotlib when it is installed, else with PIL.
"""

from __future__ import annotations

import io
from collections.abc import Sequence
from pathlib import Path
from typing import Any

from traj_vln_mj.atomic import atomic_write_bytes, atomic_write_json, atomic_write_text
from traj_vln_mj.faults.suite import ScenarioResult, SuiteSettings

_COLUMNS = (
    "scenario",
    "n",
    "SR",
    "NE m",
    "turn max deg",
    "wp err m",
    "track m",
    "stalls",
    "falls",
    "result",
)


def suite_passed(results: Sequence[ScenarioResult]) -> bool:
    """No scenario failed (skipped ones do not count)."""
    return all(r.passed is not False for r in results)


def _num(value: float | None, digits: int = 2) -> str:
    return "-" if value is None else f"{value:.{digits}f}"


def _cells(r: ScenarioResult) -> list[str]:
    verdict = {True: "pass", False: "FAIL", None: "skipped"}[r.passed]
    return [
        r.name,
        str(r.episodes),
        _num(r.sr),
        _num(r.ne_m),
        _num(r.turn_error_deg_max),
        _num(r.waypoint_error_m_mean, 3),
        _num(r.tracking_error_m_mean, 3),
        str(r.stalls),
        str(r.falls),
        verdict,
    ]


def format_table(results: Sequence[ScenarioResult]) -> str:
    """A fixed-width table, one row per scenario."""
    rows = [list(_COLUMNS), *(_cells(r) for r in results)]
    widths = [max(len(row[i]) for row in rows) for i in range(len(_COLUMNS))]
    lines = ["  ".join(c.ljust(w) for c, w in zip(row, widths, strict=True)) for row in rows]
    lines.insert(1, "-" * len(lines[0]))
    return "\n".join(lines)


def format_markdown(results: Sequence[ScenarioResult], header: dict[str, Any]) -> str:
    """``faults.md``: the settings and a Markdown table (with each failure's misses)."""
    verdict = "passed" if suite_passed(results) else "FAILED"
    lines = [
        f"# Fault suite: {header['controller']['name']} on the {header['plant']} plant: {verdict}",
        "",
        "| " + " | ".join(_COLUMNS) + " |",
        "|" + "---|" * len(_COLUMNS),
    ]
    lines += ["| " + " | ".join(_cells(r)) + " |" for r in results]
    notes = [
        f"- {r.name}: {'; '.join(r.misses) or r.reason}" for r in results if r.misses or r.reason
    ]
    if notes:
        lines += ["", *notes]
    return "\n".join(lines) + "\n"


def header_of(suite: SuiteSettings, controller: dict[str, Any]) -> dict[str, Any]:
    """The settings part of ``faults.json``."""
    config = suite.controller.config
    return {
        "controller": controller,
        "controller_config": str(config) if config is not None else None,
        "plant": suite.plant,
        "episodes_per_scenario": suite.episodes_per_scenario,
    }


def write_outputs(
    results: Sequence[ScenarioResult], header: dict[str, Any], out: Path
) -> dict[str, Path]:
    """Write ``faults.json``, ``faults.md`` and ``faults.png`` into ``out``; their paths."""
    out.mkdir(parents=True, exist_ok=True)
    payload = {
        **header,
        "passed": suite_passed(results),
        "scenarios": [r.as_dict() for r in results],
    }
    paths = {"json": out / "faults.json", "md": out / "faults.md", "png": out / "faults.png"}
    atomic_write_json(paths["json"], payload)
    atomic_write_text(paths["md"], format_markdown(results, header))
    plot(results, paths["png"])
    return paths


def _color(r: ScenarioResult) -> tuple[int, int, int]:
    return {True: (60, 160, 80), False: (200, 60, 50), None: (170, 170, 170)}[r.passed]


def plot(results: Sequence[ScenarioResult], path: Path) -> Path:
    """One NE bar per scenario, coloured by the verdict (matplotlib, else PIL)."""
    try:
        return _plot_matplotlib(results, path)
    except ImportError:
        return _plot_pil(results, path)


def _plot_matplotlib(results: Sequence[ScenarioResult], path: Path) -> Path:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(figsize=(max(6.0, 0.6 * len(results)), 3.6))
    values = [r.ne_m or 0.0 for r in results]
    colors = [tuple(c / 255 for c in _color(r)) for r in results]
    ax.bar(range(len(results)), values, color=colors)
    ax.set_xticks(range(len(results)), [r.name for r in results], rotation=60, ha="right")
    ax.set_ylabel("NE (m)")
    ax.set_title("fault suite: green pass, red fail, grey skipped")
    fig.tight_layout()
    buf = io.BytesIO()
    fig.savefig(buf, format="png", dpi=100)
    plt.close(fig)
    atomic_write_bytes(path, buf.getvalue())
    return path


def _plot_pil(results: Sequence[ScenarioResult], path: Path) -> Path:
    from PIL import Image, ImageDraw

    width, height, bar = 60 + 70 * len(results), 320, 50
    image = Image.new("RGB", (width, height), "white")
    draw = ImageDraw.Draw(image)
    top = max([r.ne_m or 0.0 for r in results] + [0.5])
    for k, r in enumerate(results):
        h = int(220 * (r.ne_m or 0.0) / top)
        x = 40 + 70 * k
        draw.rectangle([x, 250 - h, x + bar, 250], fill=_color(r))
        draw.text((x, 260 + 12 * (k % 4)), r.name[:12], fill="black")
    buf = io.BytesIO()
    image.save(buf, format="PNG")
    atomic_write_bytes(path, buf.getvalue())
    return path


__all__ = ["format_markdown", "format_table", "header_of", "plot", "suite_passed", "write_outputs"]
