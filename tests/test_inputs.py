"""One validation layer under both entry points: the command line and uniada_sim.api refuse the same bad
values, before any work, in one line carrying the same expectation (uniada_sim/inputs.py)."""
import math

import pytest

from uniada_sim import api, inputs
from uniada_sim.cli_parsers import build_parser
from uniada_sim.errors import UserError

E_COUNT, E_SEED, E_LEVELS, E_ART = (inputs.COUNT.expected, inputs.SEED.expected, inputs.LEVELS.expected,
                                    inputs.ARTIFACTS.expected)
# (command line, its bad text, the API call, its keyword and value, the expectation both name)
CASES = [
    (["compare", "--episodes", "0"], "0", lambda: api.compare(episodes=0), "episodes", 0, E_COUNT),
    (["drive", "--episodes", "1000000000"], "1000000000", lambda: api.drive(episodes=10**9), "episodes", 10**9, E_COUNT),
    (["compare", "--eps", "nan"], "nan", lambda: api.compare(eps=math.nan), "eps", math.nan, E_LEVELS),
    (["compare", "--eps", "0"], "0", lambda: api.compare(eps=0), "eps", 0, E_LEVELS),
    (["compare", "--eps", "1000000"], "1000000", lambda: api.compare(eps=1e6), "eps", 1e6, E_LEVELS),
    (["compare", "--eps", "-2"], "-2", lambda: api.compare(eps=-2), "eps", -2, E_LEVELS),
    (["compare", "--seed", "-1"], "-1", lambda: api.compare(seed=-1), "seed", -1, E_SEED),
    (["compare", "--seed", "1.5"], "1.5", lambda: api.compare(seed=1.5), "seed", 1.5, E_SEED),
    (["drive", "--seed", "4294967296"], "4294967296", lambda: api.drive(seed=2**32), "seed", 2**32, E_SEED),
    (["drive", "--noise-eps", "inf"], "inf", lambda: api.drive(noise_eps=math.inf), "noise_eps", math.inf, E_LEVELS),
    (["drive", "--workers", "0"], "0", lambda: api.drive(workers=0), "workers", 0, E_COUNT),
    (["sweep", "--artifacts", "10"], "10", lambda: api.sweep(artifacts=10), "artifacts", 10, E_ART),
    (["bench", "--episodes", "0"], "0", lambda: api.bench(episodes=0), "episodes", 0, E_COUNT),
    (["bench", "--artifacts", "0"], "0", lambda: api.bench(artifacts=0), "artifacts", 0, E_ART),
    (["offline", "--runs", "0", "--recording", "x.h5"], "0",
     lambda: api.offline("highway-pilotnet", recording="x.h5", runs=0), "runs", 0, E_COUNT),
    (["offline", "--clip-len", "0", "--recording", "x.h5"], "0",
     lambda: api.offline("highway-pilotnet", recording="x.h5", clip_len=0), "clip_len", 0, E_COUNT),
]


@pytest.mark.parametrize("argv,text,call,kw,value,expected", CASES, ids=[" ".join(c[0][:3]) for c in CASES])
def test_the_cli_and_the_api_refuse_the_same_value_with_the_same_expectation(argv, text, call, kw, value, expected,
                                                                             capsys):
    with pytest.raises(SystemExit) as exit_:
        build_parser().parse_args(argv)
    assert exit_.value.code == 2
    err = capsys.readouterr().err.strip().splitlines()[-1]
    assert err.endswith(f": '{text}': expected {expected}"), err
    with pytest.raises(inputs.InputError) as got:
        call()
    assert str(got.value) == f"{kw} = {value!r}: expected {expected}"
    assert isinstance(got.value, UserError) and "\n" not in str(got.value)


@pytest.mark.parametrize("call,message", [
    (lambda: api.compare(conditions="uniada"), "conditions = 'uniada': expected a list of names, e.g. ['uniada']"),
    (lambda: api.drive(conditions="clean"), "conditions = 'clean': expected a list of names, e.g. ['clean']"),
    (lambda: api.compare(episodes=True), "episodes = True: expected a whole number from 1 to 100000"),
    (lambda: api.compare(seed="100000"), "seed = '100000': expected a whole number from 0 to 2147483647"),
    (lambda: api.sweep(eps=2), "eps = 2: expected a list of pixel levels out of 255 in (0, 255]"),
    (lambda: api.sweep(eps=[2, math.nan]), "eps[1] = nan: expected pixel levels out of 255 in (0, 255]"),
    (lambda: api.sweep(eps=[]), "eps = []: expected at least one value"),
    (lambda: api.sweep(victims="highway-pilotnet"),
     "victims = 'highway-pilotnet': expected a list of names, e.g. ['highway-pilotnet']"),
    (lambda: api.offline("highway-pilotnet", recording="x.h5", methods=[3]), "methods[0] = 3: expected a name"),
    (lambda: api.offline("highway-pilotnet", recording="x.h5", methods=["UniAda"]),
     "methods[0] = 'UniAda': expected one of " + ", ".join(sorted(__import__("uniada_sim.attacks", fromlist=["ATTACKS"]).ATTACKS))
     + " (names are lower case: 'uniada')"),
    (lambda: api.bench(protocol=2), "protocol = 2: expected one of standard-v1, standard-v2 or a Protocol"),
])
def test_the_api_refuses_what_only_a_python_caller_can_pass(call, message):
    with pytest.raises(UserError) as got:
        call()
    assert str(got.value) == message


def test_names_refuse_another_case_with_the_name_they_meant():
    with pytest.raises(inputs.InputError, match=r"methods\[0\] = 'UniAda': expected one of fgsm, uniada "
                                                r"\(names are lower case: 'uniada'\)"):
        inputs.names(["UniAda"], "methods", {"uniada", "fgsm"})
    assert inputs.names(("uniada",), "methods", {"uniada"}) == ["uniada"]
    assert inputs.checked(inputs.COUNT, 3.0, "episodes") == 3 and inputs.checked(inputs.LEVELS, 8, "eps") == 8.0
