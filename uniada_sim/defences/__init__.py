"""Defences: input transforms and output smoothing put in front of any victim, one file each.

A defended victim is a victim spec followed by ``+DEFENCE[?key=value&...]`` terms, applied left to right
to the frame before the victim sees it (``load_victim("highway-pilotnet+jpeg?quality=75+median?k=3")``).
Every command that takes ``--victim`` takes a defended one, and every attack meets the defence
*adaptively* (Athalye et al., ICML 2018): a non-differentiable transform passes gradients by BPDA
(``bpda=identity``: its backward pass is the identity), a random one is attacked with expectation
over transformation (``eot=N`` forwards averaged whenever a gradient is taken). ``bpda=none`` /
``eot=1`` give the naive, broken gradient on purpose, to show what an evaluation without the rule
reports; the reliability check then flags the result.

- ``jpeg``: JPEG round trip (libjpeg via OpenCV), ``quality`` 1-100 (75); gradient by BPDA identity, or
  (``bpda=approx``) through a differentiable JPEG.
- ``median``: k x k median filter per channel, ``k`` odd 3-9 (3); exact gradient (a subgradient).
- ``bits``: bit-depth reduction to ``bits`` 1-7 per channel (5); BPDA identity.
- ``blur``: Gaussian blur, ``sigma`` 0.3-5 pixels (1.0); exact gradient.
- ``smooth``: median smoothing of the outputs over ``n`` (15) copies with Gaussian noise of ``sigma`` (8)
  pixel levels (Chiang et al., 2020); EOT over ``eot`` (8) draws.

A new defence is one module with a class ``DEFENCE`` (a :class:`~uniada_sim.defences.base.Defence`)
and one line in :data:`DEFENCES`.
"""
from __future__ import annotations

import difflib
import importlib

from uniada_sim.defences.options import DefenceError, parse_options

#: name -> (module holding ``DEFENCE``, one-line description for --help)
DEFENCES: dict[str, tuple[str, str]] = {
    "jpeg": ("uniada_sim.defences.jpeg", "+jpeg[?quality=75&bpda=identity|approx|none] JPEG compression (Dziugaite et al. 2016)"),
    "median": ("uniada_sim.defences.median", "+median[?k=3] median filter (Xu et al. 2018, feature squeezing)"),
    "bits": ("uniada_sim.defences.bits", "+bits[?bits=5&bpda=identity|none] bit-depth reduction (Xu et al. 2018)"),
    "blur": ("uniada_sim.defences.blur", "+blur[?sigma=1.0] Gaussian blur"),
    "smooth": ("uniada_sim.defences.smoothing",
               "+smooth[?sigma=8&n=15&eot=8&seed=0] median smoothing of the outputs (Chiang et al. 2020)"),
}


def split_chain(spec: str) -> tuple[str, list[tuple[str, str]]]:
    """``BASE+jpeg?quality=75+median`` -> (``BASE``, [("jpeg", "quality=75"), ("median", "")]).

    Terms are taken from the right while they name a defence, so a path holding ``+`` stays whole;
    a trailing term whose name is close to a defence's (``+jpg``) is refused as a typo."""
    parts = str(spec).split("+")
    if len(parts) > 1 and any(not p.strip() for p in parts[1:]) and "/" not in str(spec) and "." not in parts[0]:
        raise DefenceError(f"victim {spec!r}: an empty defence term (a '+' with nothing after it); expected "
                           "SPEC+DEFENCE[?key=value&...]")
    chain: list[tuple[str, str]] = []
    while len(parts) > 1:
        name, _, query = parts[-1].partition("?")
        if name not in DEFENCES:
            if ("." not in name and "/" not in parts[-1]  # a file name is no typo of a defence
                    and difflib.get_close_matches(name, DEFENCES, n=1, cutoff=0.6)):
                raise DefenceError(f"victim {spec!r}: unknown defence {name!r}; expected one of "
                                   + ", ".join(DEFENCES))
            break
        chain.insert(0, (name, query))
        parts.pop()
    if len(chain) > MAX_CHAIN:
        raise DefenceError(f"victim {spec!r}: {len(chain)} defences in a chain; at most {MAX_CHAIN} (each is applied "
                           "to every frame, and every attack differentiates through all of them)")
    if sum(n == "smooth" for n, _ in chain) > 1:
        raise DefenceError(f"victim {spec!r}: more than one smooth term; a chain takes one (each multiplies the "
                           "frames a forward pass sees by its n, two by n x n)")
    return "+".join(parts), chain


#: the most defence terms a victim spec may chain
MAX_CHAIN = 4


def build(name: str, query: str, spec: str):
    """The :class:`~uniada_sim.defences.base.Defence` one term names, its options checked."""
    cls = importlib.import_module(DEFENCES[name][0]).DEFENCE
    return cls(**parse_options(cls, query, f"victim {spec!r}, defence {name!r}"))


def help_text() -> str:
    return "; ".join(desc for _, desc in DEFENCES.values())


__all__ = ["DEFENCES", "DefenceError", "build", "help_text", "split_chain"]
