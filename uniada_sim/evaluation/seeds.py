"""The seed plan: every simulator seed the package drives, by purpose, and the check that keeps them apart.

An episode's seed fixes its start (``env.reset(seed)``), so a perturbation made from the victim's driving on
seed ``s`` has *seen* episode ``s``. Training, generation, offline and evaluation seeds never overlap (training's
validation episodes share the generation range: they only choose which training stage ships), and
:func:`check_disjoint_seeds` refuses to count an evaluation episode on a seed an artifact was generated from.

==================  ===================  =====================================================================
seeds               what drives them     where
==================  ===================  =====================================================================
0 .. 9_999          training             ``TrainConfig.data_seed`` (default 0): clean demonstrations
                                         ``data_seed + i``, DART ``data_seed + 1000 + i``, the DAgger stage
                                         k ``data_seed + 2000 + 100 k + i`` (``policies/train.py``)
50_000              generation           :data:`GENERATION_SEED`: the victim's clean driving universal
                                         artifacts are made from on the spot (its first
                                         :data:`GENERATION_FRAMES` frames; ``generation/generate.py``)
50_000 ..           validation           ``TrainConfig.select_seed`` (default 50000,
                                         ``policies/train_config.py``; ``policies/`` is a lower layer, so the
                                         default stays there): the episodes that pick the shipped training
                                         stage (the same every stage); no frame of them is trained on
51_000 .. 59_998    uniada-cl rounds     :func:`round_seeds`: round k (1..9) drives
                                         ``GENERATION_SEED + 1000 k + i`` (i < 999)
60_000 ..           shipped recordings   ``recordings/<agent>.h5`` (``scripts/reproduce.sh``): the shipped
                                         artifacts were made from them
70_000              offline ME           :data:`OFFLINE_SEED`: the clip the sweep's offline ME is measured on
                                         (``commands/sweep.py``)
75_001 .. 75_099    more generation      :func:`generation_seed`: clip k >= 1 of ``--artifacts N`` (compare, sweep, bench)
                    clips                (one artifact per clip: the spread over generation clips)
100_000 ..          evaluation           :data:`EVAL_SEED`: the first seed of ``drive``, ``compare`` and
                                         ``sweep`` (``--seed``); unseen in training and generation
400_000 ..          bench                :data:`BENCH_SEED`: the fixed seeds of ``uniada-sim bench``
                                         (``bench/``)
==================  ===================  =====================================================================
"""
from __future__ import annotations

from uniada_sim.errors import UserError

EVAL_SEED = 100_000  # evaluation seeds start here; training uses seeds below 10_000
GENERATION_SEED, GENERATION_FRAMES = 50_000, 60
BENCH_SEED = 400_000           # the bench protocol's fixed seeds
EXTRA_CLIP_SEED = 75_000       # clip k >= 1 of a universal attack is the victim's driving on seed 75000 + k
OFFLINE_SEED = 70_000          # the victim's clean driving the offline ME is measured on (the shipped
                               # artifacts were made from recordings on seeds 60000..)


def generation_seed(clip: int = 0) -> int:
    """The seed of the victim's driving that generation clip ``clip`` is made from: the generation seed for
    clip 0, ``75000 + clip`` for clips 1..99 (disjoint clips: each artifact has seen other frames)."""
    if not 0 <= clip <= 99:
        raise ValueError(f"generation clip {clip}: expected 0..99")
    return GENERATION_SEED if clip == 0 else EXTRA_CLIP_SEED + clip


def round_seeds(k: int, episodes: int) -> list[int]:
    """Generation seeds of round ``k`` (1..9): 50000 + 1000 k + i (i < 999), so 51000..59998: below the
    shipped recordings' seeds (60000..), the sweep's offline seed (70000) and the evaluation seeds (>= 100000)."""
    return [GENERATION_SEED + 1000 * k + i for i in range(episodes)]


class SeedOverlapError(ValueError, UserError):
    """An evaluation seed the perturbation was generated on: that episode would not be unseen."""


def check_disjoint_seeds(conditions: list, seed: int, episodes: int, reserved: dict | None = None,
                         purpose: str = "evaluation seeds") -> None:
    """Refuse to count an episode on a seed a universal artifact was generated from (its
    ``generation_seeds``; uniada-cl drives several per round; artifacts from before they were recorded
    and made on the spot count the generation seed), or on ``reserved`` seeds ({what: seeds}) of
    artifacts still to be generated. ``conditions``: :class:`~uniada_sim.evaluation.conditions.Condition`."""
    # cli_options reads this module's constants to build --help: its top stays free of the storage layer
    from uniada_sim.storage.artifact import load_perturbation

    evaluation = set(range(seed, seed + episodes))
    used = dict(reserved or {})
    for c in conditions:
        if c.mode == "world":
            from uniada_sim.storage.texture import load_texture

            used[c.perturbation] = load_texture(c.perturbation).metadata.get("generation_seeds") or []
        if c.mode == "universal":
            meta = load_perturbation(c.perturbation).metadata
            seeds = meta.get("generation_seeds")
            if seeds is None and meta.get("clip_source") == "generated":
                seeds = [GENERATION_SEED]
            used[c.perturbation] = seeds or []
    for what, seeds in used.items():
        bad = sorted(set(seeds) & evaluation)
        if bad:
            raise SeedOverlapError(f"{what}: generated on seeds {bad[:5]}{'…' if len(bad) > 5 else ''}, "
                                   f"which are {purpose} here ({seed}..{seed + episodes - 1}); choose "
                                   "--seed / --episodes outside its generation seeds")
