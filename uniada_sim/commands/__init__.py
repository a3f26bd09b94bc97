"""The workflows behind the commands, one module each (drive, compare, attack, offline, record, sweep, world
sweep) and the condition factory they share.

Each takes plain values (a :class:`~uniada_sim.victims.Victim`, a scenario, paths, numbers), prints
its progress and every path it writes, and returns what it measured. Bad input raises the domain's
own error (``ScenarioError``, ``VictimError``, ``ArtifactError``, ``AttackError``, ``LockError``, ...,
all :class:`~uniada_sim.errors.UserError`), which the command line prints as one line. An interrupted job says
what it kept and exits with status 130; rerunning the same call resumes it.
"""
