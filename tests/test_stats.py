"""Statistics (uniada_sim/stats.py): the exact McNemar test, Student-t mean intervals, and the verdicts the
reports read from them."""
import pytest

from uniada_sim.stats import mcnemar_exact


def test_mcnemar_exact_against_hand_values():
    assert mcnemar_exact(0, 0) == 1.0
    assert mcnemar_exact(0, 5) == pytest.approx(2 / 32)
    assert mcnemar_exact(1, 9) == pytest.approx(2 * (1 + 10) / 1024)
    assert mcnemar_exact(3, 3) == 1.0


def test_mean_intervals_are_student_t_and_one_value_has_none_and_verdicts_read_plainly():
    import math

    from scipy import stats

    from uniada_sim.evaluation.report import _ci, verdicts
    from uniada_sim.stats import mean_ci

    m, lo, hi = mean_ci([1.0, 2.0, 3.0])
    assert m == 2.0 and hi - m == pytest.approx(stats.t.ppf(0.975, 2) * 1.0 / math.sqrt(3))
    one = mean_ci([34.6])
    assert one[0] == 34.6 and math.isnan(one[1]) and _ci(one) == "34.60 (n = 1, no interval)"
    base = {"episodes": 20, "failure_rate": 0.0, "online_me_steer_deg": (0.0, 0.0, 0.0),
            "online_me_acc_ms2": (0.0, 0.0, 0.0)}
    attacked = {**base, "failure_rate": 0.05, "online_me_acc_ms2": (0.46, 0.3, 0.6),
                "mcnemar": {"p": 1.0, "attacked_only": 1, "clean_only": 0}}
    (line,) = verdicts({"clean": base, "uniada@2": attacked})
    assert line.startswith("no: uniada@2 did not make the car fail significantly more often: it failed in 1 of 20 "
                           "episodes against 0 of 20 clean (McNemar p = 1; 1 attacked-only, 0 clean-only failures)")
    assert "acceleration by +0.46 m/s²" in line and "steering by +0.00°" in line
    strong = {**attacked, "failure_rate": 0.45, "online_me_steer_deg": (-0.001, -0.01, 0.01),
              "mcnemar": {"p": 0.0039, "attacked_only": 9, "clean_only": 0}}
    (line,) = verdicts({"clean": base, "uniada@2": strong})
    assert line.startswith("yes: uniada@2 made the car fail in 9 of 20 episodes against 0 of 20 clean (McNemar p = "
                           "0.0039;") and "steering by +0.00°" in line          # never "-0.00"
    broken = {**base, "failure_rate": 1.0}
    warning, _ = verdicts({"clean": broken, "uniada@2": {**strong, "failure_rate": 1.0}})
    assert warning.startswith("warning: clean driving already fails in all 20 episodes: no attack can raise that")
    weak = {**base, "failure_rate": 0.3}
    assert verdicts({"clean": weak, "uniada@2": strong})[0].startswith(
        "warning: clean driving already fails in 6 of 20 episodes (30%)")
    # a world surface never in view did nothing: that is said, not reported as "did not make the car fail"
    unseen = {**attacked, "surface_seen_episodes": 0}
    (line,) = verdicts({"clean": base, "world@2": unseen})
    assert line == ("NO-OP: world@2's surface was never in view of the camera in any of its 20 episodes: no "
                    "measurement of the attack (it failed in 1 of 20 episodes against 0 of 20 clean); place the "
                    "surface where the car drives past it")
    assert verdicts({"clean": base, "world@2": {**unseen, "surface_seen_episodes": 3}})[0].startswith("no: world@2")


def test_count_puts_the_plural_on_every_number_but_one():
    from uniada_sim.evaluation.report import count

    assert [count(n, "paired seed") for n in (0, 1, 2)] == ["0 paired seeds", "1 paired seed", "2 paired seeds"]
    assert count(1, "stall") == "1 stall" and count(12, "episode") == "12 episodes"
