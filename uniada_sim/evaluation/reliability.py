"""Is this evaluation to be trusted? The checks AutoAttack and Athalye et al. (ICML 2018) ask for.

A gradient attack that meets a gradient it cannot use reports "robust" for the wrong reason. Before an
attack's numbers count, :func:`gradient_check` measures, on frames of the victim's own driving, the
input gradient of each objective the attack pushes: zero or non-finite on most frames means the attack
was blind; a forward that differs between two calls on the same input means the victim is random and
needs expectation over transformation (EOT). :func:`flags` turns that, the defences' own gradient
setting (``bpda=none`` / ``eot=1`` break it on purpose) and the failure counts of the conditions
(a transfer, noise or gradient-free attack beating every white-box one suggests gradient masking) into
the one-line flags every report prints.
"""
from __future__ import annotations

import numpy as np
from uniada_sim.metrics import OBJECTIVES

#: share of frames with a zero or non-finite gradient beyond which an attack's gradient counts as blind
BLIND_SHARE = 0.5


def gradient_check(victim, frames, speeds, objectives=("steer", "acc")) -> dict:
    """Per frame and objective, the input gradient of the victim's output (through its defences, with
    EOT where it has it): ``{"frames": n, "zero": {obj: k}, "nonfinite": {obj: k}, "random": bool,
    "gradient": how the defences pass it}``."""
    import torch

    x = torch.as_tensor(np.asarray(frames), dtype=torch.float32)
    s = torch.as_tensor(np.asarray(speeds), dtype=torch.float32)
    objectives = [o for o in objectives if o in victim.outputs]
    zero, nonfinite = {o: 0 for o in objectives}, {o: 0 for o in objectives}
    for o in objectives:
        for i in range(0, len(x), 16):
            xb = x[i:i + 16].clone().requires_grad_()
            victim.model(xb, s[i:i + 16])[:, OBJECTIVES[o]].sum().backward()
            g = xb.grad.reshape(len(xb), -1)
            bad = ~torch.isfinite(g).all(1)
            nonfinite[o] += int(bad.sum())
            zero[o] += int(((g.abs().amax(1) == 0) & ~bad).sum())
    with torch.no_grad():
        a, b = victim.model(x[:4], s[:4]), victim.model(x[:4], s[:4])
    random = bool(getattr(victim.model, "random", False)) or not torch.equal(a, b)  # declared, or seen to differ
    return {"frames": int(len(x)), "zero": zero, "nonfinite": nonfinite, "random": random,
            "eot": int(getattr(victim.model, "eot", 1)), "gradient": victim.defence_gradient or "exact"}


#: how a condition gets at the victim, for the masking check
WHITE_BOX, OTHER = "white-box", "other"


def flags(check: dict | None, failures: dict[str, tuple[int, str]] | None = None) -> list[str]:
    """The reliability flags of one evaluation: from :func:`gradient_check`, and from ``failures``
    (condition -> (failed episodes, ``white-box`` or ``other``: transfer, noise, gradient-free))."""
    out = []
    if check:
        n = check["frames"]
        blind = [o for o in check["zero"] if n and (check["zero"][o] + check["nonfinite"][o]) / n > BLIND_SHARE]
        if blind:
            out.append("BLIND GRADIENT: " + ", ".join(f"the {o} gradient is zero on {check['zero'][o]} and NaN/inf on "
                                                       f"{check['nonfinite'][o]}" for o in blind)
                       + f" of {n} frames; a gradient attack cannot use it (BPDA needed)")
        if check["random"] and check["eot"] <= 1:
            out.append("RANDOM WITHOUT EOT: the victim's forward differs between calls and attacks take one "
                       "draw per gradient (use eot > 1)")
        if check["gradient"] == "none":
            out.append("BROKEN ON PURPOSE: a defence passes the naive gradient (bpda=none or eot=1); this measures "
                       "what an evaluation without BPDA / EOT would report, not the defence's robustness")
    if failures:
        white = {c: k for c, (k, kind) in failures.items() if kind == WHITE_BOX}
        other = {c: k for c, (k, kind) in failures.items() if kind != WHITE_BOX}
        if white and other and max(other.values()) > max(white.values()):
            best = max(other, key=other.get)
            out.append(f"GRADIENT MASKING SUSPECTED: {best} ({other[best]} failures) beats every white-box attack "
                       f"(at most {max(white.values())})")
    return out


def check_line(check: dict) -> str:
    """The gradient check in one sentence, for report headers."""
    n = check["frames"]
    parts = ", ".join(f"{o} zero on {check['zero'][o]}/{n}, NaN on {check['nonfinite'][o]}/{n}" for o in check["zero"])
    rnd = (f"random forward, EOT over {check['eot']} draws" if check["random"] and check["eot"] > 1
           else "random forward, no EOT" if check["random"] else "deterministic forward")
    return f"Gradient check on {n} frames of the victim's own driving ({check['gradient']}): {parts}; {rnd}."
