"""Option parsers and loaders shared by the commands (the commands themselves never import each other)."""
from __future__ import annotations

import click
import numpy as np


def split_list(text: str | None) -> tuple[str, ...] | None:
    """A comma-separated option as a tuple; None when not given; "", "none" or "frames": ()."""
    if text is None:
        return None
    text = text.strip()
    if text.lower() in ("", "none", "frames"):
        return ()
    return tuple(t.strip() for t in text.split(",") if t.strip())


def vector_mm(text: str | None, name: str) -> np.ndarray | None:
    """'x,y,z' in mm as a (3,) array in m; None when not given."""
    if text is None:
        return None
    try:
        v = np.array([float(x) for x in text.replace(" ", "").split(",")])
    except ValueError:
        raise click.BadParameter(f"'{text}' is not three numbers x,y,z (mm)", param_hint=name) from None
    if v.shape != (3,):
        raise click.BadParameter(f"expected x,y,z in mm, got {len(v)} numbers", param_hint=name)
    return v * 1e-3


def load_model_and_controller(model_arg: str, nominal_arg: str | None):
    """The calibrated model, the nominal robot it was calibrated from, and the controller's model."""
    from robots.description import load_robot  # noqa: PLC0415

    from compensation.correction.joint_space import nominal_and_controller  # noqa: PLC0415

    model = load_robot(model_arg)
    nominal, controller = nominal_and_controller(model, load_robot(nominal_arg) if nominal_arg else None, model_arg)
    if "residual_gp" in model.extras:
        click.echo("note: the model's GP residual layer is not used here (corrections and tables use its "
                   "parametric terms; `compensate predict` applies the layer)", err=True)
    return model, nominal, controller


def refuse(lines: list[str], total: int, what: str, force: bool) -> None:
    """Report the offending rows; without --force, stop with a one-line reason."""
    if not lines:
        return
    for line in lines[:50]:
        click.echo(f"  refused: {line}", err=True)
    if len(lines) > 50:
        click.echo(f"  ... and {len(lines) - 50} more", err=True)
    if not force:
        from compensation.cli import UserInputError  # noqa: PLC0415
        raise UserInputError(f"{len(lines)} of {total} {what} refused (first: {lines[0]}); nothing written "
                             "(--force writes them with status=refused)")
    click.echo(f"  --force: writing {len(lines)} refused {what} with status=refused", err=True)
