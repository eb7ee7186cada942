"""Backlash in the correction: the dead-band widths a calibrated model carries and the
backlash state of every joint at every row.

A model with backlash widths (its ``backlash`` key, robots.error_model), given the direction
each joint last moved before reaching each target (+1 / -1, the play operator's state), gets
the dead band added to the command (the joint lags the command by half the band). The
states come from the caller (an array), or from the order of the rows ("sequence": the
rows are run in order, robots.error_model.backlash_sequence, a forward-filled sign scan);
along a LIN move the play operator carries the states sample by sample.
"""
from __future__ import annotations

import numpy as np

from robots.description import Robot
from robots.error_model import backlash_sequence, error_terms_of


def backlash_widths(model: Robot) -> np.ndarray:
    """Dead-band widths (n,) rad of a calibrated model, zeros if none (robots.error_model)."""
    return error_terms_of(model).backlash


def approach_states(widths: np.ndarray, approach_direction, q_commands: np.ndarray) -> tuple[np.ndarray | None, bool]:
    """The backlash states (N, n) of the rows and whether they follow the row order.

    approach_direction: None (backlash not compensated), an array (N, n) or (n,) of +1/-1,
    or "sequence" (the states of ``q_commands`` run in order). None where the model has no
    backlash."""
    sequence = isinstance(approach_direction, str)
    if sequence and approach_direction != "sequence":
        raise ValueError(f"approach_direction: '{approach_direction}' is not 'sequence' or an array")
    if approach_direction is None or not np.any(widths):
        return None, sequence
    if sequence:
        return states_in_order(q_commands, widths), True
    return np.broadcast_to(np.asarray(approach_direction, dtype=float), q_commands.shape), False


def states_in_order(q_commands: np.ndarray, widths: np.ndarray) -> np.ndarray:
    """robots.error_model.backlash_sequence of the commands (N, n) run in order, on the joints
    with play only (each joint's play operator runs on its own; the others' states are 0): the
    same numbers, in 2/3 of the time for a model with play on three joints."""
    has = np.asarray(widths) > 0
    out = np.zeros(q_commands.shape)
    if has.any():
        out[:, has] = backlash_sequence(q_commands[:, has], widths[has])
    return out


def states_along_moves(q_start: np.ndarray, q_samples: np.ndarray, widths: np.ndarray,
                       direction: np.ndarray) -> np.ndarray:
    """Backlash states (K * S, n) at the samples of K moves, S samples each (q_samples:
    (K * S, n), move by move), the play model sample by sample (a joint may turn round
    inside a move): the K moves side by side as columns of one sequence that starts at
    q_start (K, n) in the given states (K, n)."""
    K, n = q_start.shape
    S = q_samples.shape[0] // K
    qc = np.swapaxes(q_samples.reshape(K, S, n), 0, 1)
    rows = np.concatenate([q_start[None], qc]).reshape(S + 1, K * n)
    states = backlash_sequence(rows, np.tile(widths, K), np.broadcast_to(direction, (K, n)).ravel())
    return np.swapaxes(states[1:].reshape(S, K, n), 0, 1).reshape(K * S, n)
