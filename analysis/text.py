"""A short text that names the likely error sources in words.

From the tables of analysis.residuals (a fit to measured residuals) and, optionally,
analysis.attribution (a model against a reference), e.g.

    joint 2 gear: 0.98 arcmin at twice per revolution explains 41 % of the error (0.37 mm RMS)
"""
from __future__ import annotations

import pandas as pd

from analysis.attribution import Attribution
from analysis.residuals import ORDER_WORDS, UNEXPLAINED, SourceFit


def _pct(share: float) -> str:
    p = 100 * share
    return f"{p:.0f} %" if abs(p) >= 10 else f"{p:.1f} %"


def source_sentence(row: pd.Series, harmonics: pd.DataFrame | None = None,
                    compliance: pd.DataFrame | None = None) -> str:
    """One line for one row of SourceFit.sources()."""
    kind, share, rms = row["kind"], float(row["share"]), float(row["rms_mm"])
    tail = f"explains {_pct(share)} of the error ({rms:.3f} mm RMS)"
    if kind == "gear":
        phase = ""
        if harmonics is not None and not harmonics.empty:
            h = harmonics[(harmonics["joint"] == row["joint"]) & (harmonics["order"] == row["order"])]
            if not h.empty:
                phase = f", phase {float(h['phase_deg'].iloc[0]):.0f} deg"
        words = ORDER_WORDS.get(int(row["order"]), f"{int(row['order'])} times per revolution")
        return f"joint {row['joint']} gear: {row['size']:.2f} arcmin at {words}{phase} {tail}"
    if kind == "compliance":
        extra = ""
        if compliance is not None and not compliance.empty:
            c = compliance[compliance["joint"] == row["joint"]]
            if not c.empty:
                extra = f", up to {float(c['max_deflection_arcsec'].iloc[0]) / 60:.2f} arcmin under gravity"
        return f"joint {row['joint']} compliance: {row['size']:.3g} deg/kNm{extra} {tail}"
    if kind == "backlash":
        return f"joint {row['joint']} backlash: {row['detail']} {tail}"
    if kind == "geometry":
        return f"joint {row['joint']} geometry ({row['detail']}) {tail}"
    if kind == "base":
        return f"base frame, where the robot stands ({row['detail']}) {tail}"
    if kind == "tool":
        return f"tool offset ({row['detail']}) {tail}"
    return f"{row['source']}: {tail}"


def describe_fit(fit: SourceFit, max_items: int = 6, min_share: float = 0.01) -> list[str]:
    """Sentences for the significant sources of a residual fit, largest share first."""
    src = fit.sources()
    harm, comp = fit.harmonics(), fit.compliance() if fit.torques is not None else None
    lines = []
    named = src[(src["kind"] != UNEXPLAINED) & src["significant"] & (src["share"] >= min_share)]
    for _, row in named.head(max_items).iterrows():
        lines.append(source_sentence(row, harm, comp))
    rest = src[(src["kind"] != UNEXPLAINED) & ~src.index.isin(named.head(max_items).index)]
    rest_share = float(rest["share"].sum())
    if len(rest) and abs(rest_share) >= 0.005:
        lines.append(f"all other sources together: {_pct(rest_share)} of the error")
    u = src[src["kind"] == UNEXPLAINED].iloc[0]
    lines.append(f"unexplained (noise and unmodelled effects): {u['rms_mm']:.3f} mm RMS, "
                 f"{_pct(float(u['share']))} of the error")
    return lines


def describe_attribution(att: Attribution, max_items: int = 6, min_share: float = 0.01) -> list[str]:
    """Sentences for the largest parameter groups of an attribution."""
    lines = []
    g = att.groups[att.groups["share"] >= min_share].head(max_items)
    for _, row in g.iterrows():
        detail = f" ({row['detail']})" if row["detail"] else ""
        lines.append(f"{row['group']}{detail}: {_pct(float(row['share']))} of the difference "
                     f"({row['rms_mm']:.3f} mm RMS)")
    return lines


def summary_text(fit: SourceFit, attribution: Attribution | None = None, *, model_name: str = "the model",
                 reference_name: str = "the nominal robot", notes: list[str] | None = None,
                 hotspots: pd.DataFrame | None = None, iso: pd.DataFrame | None = None) -> str:
    """The report's text: the residual error, its likely sources, where it is largest, and why."""
    s = fit.summary_stats()
    out = [f"Residual error of {model_name} (measured - predicted) over {s['poses']} poses: "
           f"mean {s['residual_mean_mm']:.3f} mm, RMS {s['residual_rms_mm']:.3f} mm, "
           f"95 % {s['residual_p95_mm']:.3f} mm, max {s['residual_max_mm']:.3f} mm."]
    for note in notes or []:
        out.append(note)
    out.append("")
    out.append("Likely sources of the residual error (share of its mean square):")
    out += [f"  - {line}" for line in describe_fit(fit)]
    out.append(f"After removing them: RMS {s['remainder_rms_mm']:.3f} mm ({s['parameters']} parameters fitted, "
               f"sigma {s['sigma_mm']:.4f} mm per axis).")
    if hotspots is not None and not hotspots.empty:
        h = hotspots.iloc[0]
        out.append("")
        out.append(f"Largest errors: joint {int(h['joint_a'])} at {h['a_lo_deg']:.0f}..{h['a_hi_deg']:.0f} deg with "
                   f"joint {int(h['joint_b'])} at {h['b_lo_deg']:.0f}..{h['b_hi_deg']:.0f} deg: mean "
                   f"{h['mean_mm']:.3f} mm ({h['ratio']:.1f} x the average, {int(h['count'])} poses).")
    if iso is not None and not iso.empty:
        out.append("")
        out.append(f"ISO 9283 over {len(iso)} revisited poses (commanded = the model's prediction, "
                   f"{int(iso['n'].min())} to {int(iso['n'].max())} visits; the standard asks for 30): "
                   f"AP_P up to {iso['AP_P'].max():.3f} mm, RP_l up to {iso['RP_l'].max():.3f} mm.")
    if attribution is not None:
        st = attribution.stats
        out.append("")
        out.append(f"{model_name} against {reference_name} over the same poses: they differ by "
                   f"{st['exact_rms_mm']:.3f} mm RMS (max {st['exact_max_mm']:.3f} mm); by parameter group:")
        out += [f"  - {line}" for line in describe_attribution(attribution)]
        if st.get("linearisation_rms_mm", 0.0) > 0.05 * max(st["exact_rms_mm"], 1e-12):
            out.append(f"  (the linear split misses {st['linearisation_rms_mm']:.3f} mm RMS: large deviations)")
    return "\n".join(out) + "\n"


__all__ = ["describe_attribution", "describe_fit", "source_sentence", "summary_text"]
