"""Adam on the tuning objective (``mvpnav_jax.tuning_loss``) over recorded decisions.

Adam because the eight parameters differ in scale and curvature by orders of magnitude (a
Gaussian's width in metres, a rate per metre, a weight in [0, 1]): its per-parameter step
normalisation makes the learning rate a step in the unconstrained (log-scale) space, the same for
every parameter. Full-batch steps: 1,000 decisions take well under a second, and the objective
is then deterministic, so the training curve is the optimiser's and not a minibatch's noise. The
parameters kept are those of the step with the lowest validation loss (the defaults included),
so tuning can only be chosen where it helps on houses it did not train on.
"""
from __future__ import annotations

import time
from typing import Callable, Sequence

import jax
import jax.numpy as jnp
import optax

from mvpnav_jax import (TUNED, DecisionCells, PlannerParams, constrain_params, decision_costs,
                        tuning_loss, unconstrain_params)

__all__ = ["fit", "mean_costs", "adam_step", "check_fixed"]


def mean_costs(u: dict, base: PlannerParams, groups: Sequence[DecisionCells],
               temperature: float) -> tuple[jax.Array, jax.Array]:
    """(soft, hard) mean goal cost over ``groups``' decisions: the objective, and the cost of
    the argmax the planner would pick."""
    params = constrain_params(u, base)
    soft = hard = count = 0.0
    for cells in groups:
        s, h = decision_costs(params, cells, temperature)
        soft = soft + jnp.sum(cells.weight * s)
        hard = hard + jnp.sum(cells.weight * h)
        count = count + jnp.sum(cells.weight)
    return soft / count, hard / count


def check_fixed(fixed: Sequence[str]) -> None:
    """Raises ValueError naming each of ``fixed`` that is not a tuned parameter."""
    unknown = sorted(set(fixed) - set(TUNED))
    if unknown:
        raise ValueError(f"cannot fix {', '.join(unknown)}: not a tuned parameter (one of "
                         f"{', '.join(TUNED)})")


def adam_step(base: PlannerParams, learning_rate: float, temperature: float,
              fixed: Sequence[str] = ()):
    """(step, u, state): the jitted ``step(u, state, groups) -> (u, state, loss)``, one Adam
    update of the tuning loss over ``groups``, and where it starts (``base``' values). The
    ``fixed`` parameters keep ``base``' values."""
    check_fixed(fixed)
    opt = optax.partition({"tuned": optax.adam(learning_rate), "fixed": optax.set_to_zero()},
                          {n: "fixed" if n in fixed else "tuned" for n in TUNED})

    @jax.jit
    def step(u, state, groups):
        loss, grads = jax.value_and_grad(lambda v: tuning_loss(v, base, groups, temperature))(u)
        updates, state = opt.update(grads, state, u)
        return optax.apply_updates(u, updates), state, loss

    u = unconstrain_params(base)
    return step, u, opt.init(u)


def fit(train: Sequence[DecisionCells], validation: Sequence[DecisionCells],
        base: PlannerParams, *,
        steps: int, learning_rate: float, temperature: float, fixed: Sequence[str] = (),
        on_step: Callable[[int, dict], None] | None = None) -> dict:
    """Optimise ``base``'s tuned fields but the ``fixed`` on ``train``, watching ``validation``.

    Returns:
      {"loss": training loss before each step, "validation_loss", "validation_hard_cost": the
      soft and hard validation costs after each step (index 0: the defaults), "params": the
      tuned values after each step, "best_step", "best": PlannerParams of the best step,
      "step_s": seconds per step (median), "compile_s"}
    """
    step, u, state = adam_step(base, learning_rate, temperature, fixed)
    evaluate = jax.jit(lambda u, groups: mean_costs(u, base, groups, temperature))
    history = {"loss": [], "validation_loss": [], "validation_hard_cost": [], "params": []}

    def watch(u):
        soft, hard = evaluate(u, list(validation))
        values = constrain_params(u, base)
        history["validation_loss"].append(float(soft))
        history["validation_hard_cost"].append(float(hard))
        history["params"].append({n: float(getattr(values, n)) for n in TUNED})

    started = time.perf_counter()
    watch(u)
    times, kept = [], [u]
    for k in range(steps):
        t = time.perf_counter()
        u, state, loss = step(u, state, list(train))
        loss = float(loss)
        times.append(time.perf_counter() - t)
        history["loss"].append(loss)
        watch(u)
        kept.append(u)
        if on_step is not None:
            on_step(k, {"loss": loss, "validation_loss": history["validation_loss"][-1]})
    best = min(range(len(kept)), key=lambda k: history["validation_loss"][k])
    times_sorted = sorted(times[1:] or times)
    return {**history, "best_step": best, "best": constrain_params(kept[best], base),
            "step_s": times_sorted[len(times_sorted) // 2] if times_sorted else None,
            "compile_s": (times[0] if times else 0.0), "wall_s": time.perf_counter() - started}
