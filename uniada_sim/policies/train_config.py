"""The training configuration: one documented field per ``uniada-sim train`` flag (its comment is the
flag's help). Kept apart from ``train.py`` so that building the command line needs no torch."""
from __future__ import annotations

from dataclasses import asdict, dataclass, field, fields

from uniada_sim.sim.expert_config import ExpertConfig

#: ExpertConfig fields training sets itself (DART's executed-action noise), not flags of ``train``
TEACHER_FIXED = ("noise_std", "noise_prob")


@dataclass
class TrainConfig:
    scenario: str = "highway"                 # envs/<scenario>.toml
    arch: str = "pilotnet"                    # pilotnet | cilrs
    speed_features: int = 0                   # pilotnet: >0 encodes the speed into this many features after
                                              # the dropout (0: the original single, dropped-out input)
    out: str = "agents/highway-pilotnet"      # agent folder
    seed: int = 0                             # torch seed; demonstration seeds start at data_seed
    data_seed: int = 0                        # episode seeds for demonstrations (evaluation uses >= 100000)
    clean_episodes: int = 10                  # expert episodes without noise
    noisy_episodes: int = 30                 # DART episodes
    noise_std: tuple = (0.3, 0.15)            # executed-action noise std, normalised (acc, steer)
    expert: ExpertConfig = field(default_factory=ExpertConfig)  # the teacher: flags --expert-<field>
                                              # (sim/expert_config.py; its noise is DART's, set per episode)
    epochs: int = 12                          # epochs on the demonstrations
    dagger_iters: int = 3                     # DAgger rounds
    dagger_episodes: int = 10                 # policy-driven episodes per round
    dagger_epochs: int = 6                    # epochs after each round (on all data)
    dagger_noise: float = 8.0                 # uniform pixel noise [levels] the policy sees while it drives
                                              # in the later DAgger rounds (frames are stored clean)
    dagger_noise_from: int = 4                # first DAgger round that drives with that noise
    final_epochs: int = 0                     # a last fit on all aggregated data after the DAgger rounds
    ema: float = 0.0                          # decay of an exponential moving average of the weights per step
                                              # (0: off); the average drives the DAgger rounds and is shipped
    select_episodes: int = 0                  # >0: after each stage the policy drives this many validation
                                              # episodes; the stage with the fewest failures (crash, off-road,
                                              # 5 s standstill) ships
    select_seed: int = 50000                  # first validation seed (same seeds every stage; evaluation >= 100000)
    batch_size: int = 64
    lr: float = 1e-3                          # Adam
    lr_final: float = 1e-4                    # cosine decay target within each fit
    weight_decay: float = 1e-5
    steer_weight: float = 4.0                 # loss weight of steering vs acceleration
    speed_weight: float = 0.05                # CILRS speed-prediction loss weight
    aug_noise: float = 12.0                   # max amplitude of uniform / sign pixel noise [levels]
    aug_brightness: float = 15.0              # max brightness offset [levels]
    aug_contrast: float = 0.15                # max relative contrast change
    adv_eps: float = 0.0                      # >0: universal adversarial training (Shafahi et al. 2020): one
                                              # universal perturbation of this bound [levels] ascends the
                                              # training loss every minibatch and is added to the training frames
    adv_step: float = 0.25                    # its signed-gradient step per minibatch [levels]
    adv_fraction: float = 0.5                 # fraction of each minibatch trained on perturbed frames (the
                                              # rest clean, so clean driving keeps its own data)
    workers: int = 2                          # processes for demonstrations and DAgger rollouts
    recordings: list = field(default_factory=list)  # extra recordings to train on (paths)

    def problems(self) -> list[str]:
        """What is wrong with this config, one line each (empty when it can train), checked before any
        demonstration is collected: counts, rates, the architecture and every extra recording."""
        import math

        out = []
        for f in fields(self):
            v = getattr(self, f.name)
            if isinstance(v, (bool, ExpertConfig)):
                continue
            if isinstance(v, (int, float)) and (not math.isfinite(v) or v < 0):
                out.append(f"--{f.name.replace('_', '-')} {v}: expected a finite number >= 0")
        for name in ("batch_size", "workers", "epochs"):
            if getattr(self, name) < 1:
                out.append(f"--{name.replace('_', '-')} {getattr(self, name)}: expected a whole number >= 1")
        if self.arch not in ("pilotnet", "cilrs"):
            out.append(f"--arch {self.arch!r}: expected pilotnet or cilrs")
        if not 0 <= self.ema < 1:
            out.append(f"--ema {self.ema}: expected a decay in [0, 1)")
        if len(self.noise_std) != 2 or any(not 0 <= float(x) < float("inf") for x in self.noise_std):
            out.append(f"--noise-std {' '.join(map(str, self.noise_std))}: expected two stds >= 0 (acc, steer)")
        if not 0 < self.adv_fraction <= 1:
            out.append(f"--adv-fraction {self.adv_fraction}: expected a fraction in (0, 1]")
        if self.adv_eps > 0 and not 0 < self.adv_step <= self.adv_eps:
            out.append(f"--adv-step {self.adv_step}: expected a step in (0, --adv-eps {self.adv_eps}] [levels]")
        if self.arch == "cilrs" and self.speed_features:
            out.append(f"--speed-features {self.speed_features}: only PilotNet has a speed encoder (CILRS has its own)")
        from uniada_sim.sim.config import ScenarioError, load_scenario

        try:
            cam = load_scenario(self.scenario)["camera"]
            shape = (cam["height"], cam["width"], 3)
        except (ScenarioError, KeyError) as err:
            return out + [f"--scenario {self.scenario}: {err}"]
        if self.recordings:
            from uniada_sim.storage.recording import Recording, RecordingError

            for p in self.recordings:
                try:
                    with Recording(p) as rec:
                        if tuple(rec.frame_shape) != shape:
                            out.append(f"--recordings {p}: frames {tuple(rec.frame_shape)}, the {self.scenario} "
                                       f"camera renders {shape}")
                except RecordingError as err:
                    out.append(f"--recordings: {err}")
        return out


def teacher_kwargs(tc) -> dict:
    """ExpertConfig arguments of the teacher of a TrainConfig or of an agent's stored ``train_config``:
    nested under ``expert`` (this version) or as the flat ``expert_<field>`` keys older agents stored;
    a key an agent lacks takes the default."""
    if isinstance(tc, TrainConfig):
        given = asdict(tc.expert)
    else:
        given = dict(tc.get("expert") or {})
        given.update({k[len("expert_"):]: v for k, v in tc.items() if k.startswith("expert_")})
    default = asdict(ExpertConfig())
    return {k: type(d)(given.get(k, d)) if not isinstance(d, tuple) else tuple(given.get(k, d))
            for k, d in default.items() if k not in TEACHER_FIXED}


def train_config_from(stored: dict) -> "TrainConfig":
    """A TrainConfig from an agent's stored ``train_config`` (nested or the old flat teacher keys)."""
    names = {f.name for f in fields(TrainConfig)} - {"expert"}
    kw = {k: (tuple(v) if k == "noise_std" else v) for k, v in stored.items() if k in names}
    return TrainConfig(**kw, expert=ExpertConfig(**teacher_kwargs(stored)))


def chosen_stage(selection: list[dict]) -> dict:
    """The validated stage that ships: fewest failures, ties to the later stage (more data)."""
    return min(reversed(selection), key=lambda r: r["validation_failures"])
