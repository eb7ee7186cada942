"""One self-contained HTML page of a run directory: its figures, statistics and texts.

Reads what the commands wrote (JSON summaries, PNG figures, text summaries, small CSV
tables) from a run directory and its sub-directories, and embeds everything (figures as
base64 data URIs), so the page reads offline and can be mailed as one file.
"""
from __future__ import annotations

import base64
import html
import json
from pathlib import Path

import pandas as pd

from robots.io import MANIFEST

STAT_KEYS = ("mean_mm", "rms_mm", "p95_mm", "max_mm")
SECTION_ORDER = ("summary", "calibration", "tracker", "vio", "fusion", "fuse", "plan", "correct", "correction",
                 "table", "attribute", "attribution")
MAX_CSV_ROWS = 15
MAX_FIGURES = 40


def stat_rows(data, prefix: str = "") -> list[tuple[str, dict]]:
    """Every block of the JSON that carries accuracy statistics, with its path as label."""
    rows = []
    if isinstance(data, dict):
        if all(k in data for k in STAT_KEYS[:2]):
            rows.append((prefix or "(top)", data))
        for key, value in data.items():
            rows += stat_rows(value, f"{prefix}.{key}" if prefix else str(key))
    elif isinstance(data, list) and len(data) <= 50:
        for i, value in enumerate(data):
            rows += stat_rows(value, f"{prefix}[{i}]")
    return rows


def _stats_table(rows: list[tuple[str, dict]]) -> str:
    head = "<tr><th>where</th><th>n</th>" + "".join(f"<th>{k.replace('_mm', '')} (mm)</th>" for k in STAT_KEYS) + "</tr>"
    body = []
    for label, block in rows:
        cells = "".join(f"<td>{block[k]:.4f}</td>" if isinstance(block.get(k), (int, float)) else "<td></td>"
                        for k in STAT_KEYS)
        n = block.get("n", "")
        body.append(f"<tr><td>{html.escape(label)}</td><td>{n}</td>{cells}</tr>")
    return f"<table>{head}{''.join(body)}</table>"


def _scalars(data: dict) -> str:
    items = [(k, v) for k, v in data.items() if isinstance(v, (str, int, float, bool)) and not isinstance(v, dict)]
    if not items:
        return ""
    rows = "".join(f"<tr><td>{html.escape(str(k))}</td><td>{html.escape(_fmt(v))}</td></tr>" for k, v in items)
    return f"<table class='kv'>{rows}</table>"


def _fmt(v) -> str:
    if isinstance(v, float):
        return f"{v:.6g}"
    return str(v)


def _section_key(path: Path, run_dir: Path) -> tuple[int, str]:
    rel = path.relative_to(run_dir)
    name = (rel.parts[0] if len(rel.parts) > 1 else rel.stem).lower()
    for i, key in enumerate(SECTION_ORDER):
        if name.startswith(key):
            return i, str(rel)
    return len(SECTION_ORDER), str(rel)


def build_report(run_dir: str | Path, title: str | None = None) -> str:
    run_dir = Path(run_dir)
    if not run_dir.is_dir():
        raise FileNotFoundError(f"{run_dir}: not a run directory")
    skip = ("cam0", "imu0", "joints", "state_groundtruth_estimate0", "data")
    files = [p for p in sorted(run_dir.rglob("*")) if p.is_file() and p.name != MANIFEST
             and not any(part in skip for part in p.relative_to(run_dir).parts[:-1])
             and not any(part.startswith(".") for part in p.relative_to(run_dir).parts)]  # staging left by a kill
    jsons = sorted((p for p in files if p.suffix == ".json"), key=lambda p: _section_key(p, run_dir))
    pngs = sorted((p for p in files if p.suffix == ".png"), key=lambda p: _section_key(p, run_dir))[:MAX_FIGURES]
    texts = sorted((p for p in files if p.suffix == ".txt"), key=lambda p: _section_key(p, run_dir))
    csvs = sorted((p for p in files if p.suffix == ".csv" and p.stat().st_size < 2_000_000),
                  key=lambda p: _section_key(p, run_dir))
    if not (jsons or pngs or texts or csvs):
        raise FileNotFoundError(f"{run_dir}: no results found (expected JSON, PNG, TXT or CSV files)")
    parts = [f"<h1>{html.escape(title or f'Run {run_dir.name}')}</h1>",
             f"<p class='meta'>{html.escape(str(run_dir.resolve()))}</p>"]
    all_stats = []
    for p in jsons:
        try:
            data = json.loads(p.read_text())
        except json.JSONDecodeError:
            continue
        all_stats += [(f"{p.relative_to(run_dir)}: {label}", block) for label, block in stat_rows(data)]
    if all_stats:
        parts.append("<h2>Position accuracy</h2>" + _stats_table(all_stats))
    for p in texts:
        parts.append(f"<h2>{html.escape(str(p.relative_to(run_dir)))}</h2><pre>{html.escape(p.read_text()[:20000])}</pre>")
    for p in jsons:
        try:
            data = json.loads(p.read_text())
        except json.JSONDecodeError:
            continue
        if isinstance(data, dict):
            kv = _scalars(data)
            if kv:
                parts.append(f"<h2>{html.escape(str(p.relative_to(run_dir)))}</h2>{kv}")
    if pngs:
        parts.append("<h2>Figures</h2>")
        for p in pngs:
            data = base64.b64encode(p.read_bytes()).decode("ascii")
            parts.append(f"<figure><img src='data:image/png;base64,{data}'/><figcaption>"
                         f"{html.escape(str(p.relative_to(run_dir)))}</figcaption></figure>")
    for p in csvs:
        try:
            df = pd.read_csv(p, nrows=MAX_CSV_ROWS)
        except (pd.errors.ParserError, pd.errors.EmptyDataError, UnicodeDecodeError):
            continue
        parts.append(f"<h3>{html.escape(str(p.relative_to(run_dir)))} (first rows)</h3>"
                     + df.to_html(index=False, float_format=lambda v: f"{v:.5g}", border=0))
    style = ("body{font-family:sans-serif;max-width:1100px;margin:2em auto;color:#222}"
             "table{border-collapse:collapse;margin:0.5em 0;font-size:90%}"
             "td,th{border-bottom:1px solid #ddd;padding:3px 8px;text-align:right}"
             "td:first-child,th:first-child{text-align:left}"
             "img{max-width:100%;border:1px solid #ccc}pre{background:#f6f6f6;padding:8px;overflow-x:auto}"
             ".meta{color:#777}")
    return (f"<!DOCTYPE html><html><head><meta charset='utf-8'><title>{html.escape(title or run_dir.name)}"
            f"</title><style>{style}</style></head><body>{''.join(parts)}</body></html>")
