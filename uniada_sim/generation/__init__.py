"""The artifacts: universal perturbations and world textures made from a victim's driving.

``generate`` finds or makes one artifact per (victim, method, eps, settings, clip, scenario), one maker per
file; ``uniada_cl`` and ``rounds`` are UniAda's closed-loop rounds (drive, weight the frames, optimise again);
``world`` makes world-surface textures the same way; ``schedule`` shares one local pool between
generations and the episodes waiting on them.
"""
