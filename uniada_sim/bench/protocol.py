"""The bench's protocols: named and versioned (:data:`PROTOCOLS`), the rules written once (RobustBench's
``model_info`` and AutoAttack's ``version=`` are the anchors). A change to the ensemble, the eps or the rules is a
new version, never a silently different leaderboard. A new protocol is one entry of :data:`PROTOCOLS`
(``bench --protocol`` offers what it holds). Torch-free: the command line's parser reads the registry."""
from __future__ import annotations

from dataclasses import asdict, dataclass, field, replace

from uniada_sim.attacks import clips
from uniada_sim.errors import UsageError
from uniada_sim.evaluation.seeds import BENCH_SEED


@dataclass(frozen=True)
class Protocol:
    """The bench, the same for every victim (only its size may change, and the card says so). Named and
    versioned (:data:`PROTOCOLS`): a change to the ensemble is a new version, never a silently different
    leaderboard; a card records the ``name`` and ``version`` it ran."""
    name: str = "standard"                        #: the protocol's name (with ``version``: :attr:`label`)
    version: int = 2                              #: bumped whenever the ensemble, eps or rules change
    eps: tuple[float, ...] = (2.0, 4.0, 8.0)      #: L-inf bounds [pixel levels out of 255]
    episodes: int = 20                            #: paired episodes per condition
    seed: int = BENCH_SEED                        #: the first bench seed
    universal: tuple[str, ...] = ("uniada", "uniada-cl")   #: white-box universal attacks, generated here
    #: white-box per-frame attacks; v2's pgd-online reaches eps (PA's ``reach-bound``: max(4, ceil(1.25 eps))
    #: steps of 1 level), no random restarts (``benchmarks/pgd_restarts.py``: results/pgd-restarts.json)
    online: tuple[str, ...] = ("fgsm-online", "pgd-online")
    transfer: bool = True                         #: UniAda made on the surrogate, injected unchanged
    #: artifacts per universal attack and eps, each made from another clip of the driving (the generation
    #: seeds 50000, 75001, ...); uniada-cl makes one, its rounds driving fixed seeds. Cards made before this
    #: field existed had one (``artifacts(card)``).
    artifacts: int = 3
    #: hyperparameter overrides per universal method; empty in the protocol (the tests shrink it; a card of
    #: another protocol says so)
    params: dict = field(default_factory=dict)

    @property
    def label(self) -> str:
        """``standard-v2``: what ``bench --protocol`` takes and the leaderboard's folder and table are named."""
        return f"{self.name}-v{self.version}"

    def is_default(self) -> bool:
        """Whether this is a registered protocol as registered (its size aside)."""
        ref = PROTOCOLS.get(self.label)
        return ref is not None and asdict(self) == asdict(replace(ref, episodes=self.episodes))

    def clips(self, method: str) -> int:
        """How many artifacts ``method`` (a universal attack, or "transfer") gets per eps."""
        return self.artifacts if method == "transfer" else clips(method, self.artifacts)

    def size(self) -> tuple[int, int]:
        """(conditions, generations on the victim) of the protocol: the episodes are conditions x episodes;
        the surrogate's ``artifacts`` x eps generations come on top, once per surrogate."""
        per_eps = sum(self.clips(m) for m in self.universal) + len(self.online) + (self.artifacts if self.transfer else 0)
        return 2 + per_eps * len(self.eps), sum(self.clips(m) for m in self.universal) * len(self.eps)

    def describe(self) -> str:
        """The ensemble in words, for the leaderboard's table heading."""
        return (f"worst case per episode over {', '.join(self.universal)}"
                + (", a transfer perturbation" if self.transfer else "") + f" and {' / '.join(self.online)} "
                f"at eps {', '.join(f'{e:g}' for e in self.eps)}; {self.episodes} paired episodes from seed "
                f"{self.seed}; {self.artifacts} artifacts per universal attack and eps")


#: the registered protocols by label, oldest first; the last is the default of ``bench``
PROTOCOLS = {
    "standard-v1": Protocol(version=1, online=("fgsm-online", "pa-online")),
    "standard-v2": Protocol(),
}


DEFAULT_PROTOCOL = "standard-v2"


#: what changed in each version, for the leaderboard (one line each)
CHANGES = {
    "standard-v1": "pa-online takes the UniAda authors' 4 steps of 1 level at every eps, so at eps 8 it moves at "
                   "most 4 levels; most rows ran at half size (10 episodes, 1 artifact).",
    "standard-v2": "pgd-online (PA with enough steps of 1 level to reach eps: 4, 5 and 10 at eps 2, 4, 8; no "
                   "random restarts: `benchmarks/pgd_restarts.py` found they add under 5% mean error) replaces "
                   "pa-online; every card records its commit, code fingerprint, packages and host.",
}


def protocol_named(label: str) -> Protocol:
    """The registered protocol ``label``; a ``UsageError`` naming the choices otherwise."""
    if label not in PROTOCOLS:
        raise UsageError(f"--protocol {label!r}: expected one of {', '.join(PROTOCOLS)}")
    return PROTOCOLS[label]


def protocol_label(card: dict) -> str:
    """The protocol a card ran: its recorded name and version (cards made before protocols were named are
    ``standard-v1``)."""
    p = card["protocol"]
    return f"{p.get('name', 'standard')}-v{p.get('version', 1)}"


def artifacts(card: dict) -> int:
    """Artifacts per universal attack of a card (one for cards made before the protocol said)."""
    return card["protocol"].get("artifacts", 1)
