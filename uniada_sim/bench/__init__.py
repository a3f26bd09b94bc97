"""``uniada-sim bench``: one fixed robustness protocol per victim, the worst case over a fixed attack
ensemble, a robustness card, and the leaderboard made from the cards.

The rules it follows are those of the trusted robustness evaluations (RobustBench, AutoAttack; Athalye
et al. 2018): the protocol is the same for every victim and is never tuned to one; the headline is the
worst case over the ensemble *per episode* (a seed counts as broken when any attack broke it); every
gradient attack meets a defence adaptively (BPDA / EOT, :mod:`uniada_sim.defences`); and what makes a
number untrustworthy is flagged in the card (:mod:`uniada_sim.evaluation.reliability`).

The protocol (:class:`~uniada_sim.bench.protocol.Protocol`), on the bench seeds ``BENCH_SEED ..`` (:mod:`~uniada_sim.evaluation.seeds`),
never used for generation, training or any other report:

1. clean driving and the expert on the same seeds: failures and the distance against the expert's;
2. at eps 2, 4 and 8 levels: ``uniada`` and ``uniada-cl`` (universal, white-box, generated from the
   victim's own driving), ``transfer`` (UniAda made on a named surrogate victim and injected unchanged:
   the black-box case), ``fgsm-online`` and ``pgd-online`` (white-box, per frame; standard-v1 had ``pa-online``); ``uniada`` and
   ``transfer`` as ``artifacts`` (3) perturbations each, made from disjoint clips of the driving
   (``uniada@2``, ``uniada@2#2``, ...: one clip's artifact is one draw of the attack), ``uniada-cl`` as one
   (its rounds drive fixed generation seeds);
3. per eps, the worst case and the strongest single attack, with Wilson intervals and McNemar against
   clean; per attack made from several clips, the failures of each artifact, their median [min, max] and
   the pooled rate; the breaking eps (the smallest eps whose worst-case interval lies above clean's).

An episode's outcome here is a *failure* (crash or off-road) or a *stall* (standing still for 5 s or more,
:mod:`~uniada_sim.sim.outcomes`): a car that stops in its lane does not get where it drives to, so in the
bench a stall counts as failing. Everything runs through the one closed-loop evaluator, resumable from
``<out>/episodes.jsonl``; the card is ``bench.json`` and ``bench.md``; ``publish`` adds it to
``docs/leaderboard/`` and regenerates ``docs/leaderboard.md`` (:func:`~uniada_sim.bench.leaderboard.write_leaderboard`).
"""
