"""Scenario files: one TOML file -> one frozen, validated :class:`Scenario`.

Validation happens here, once, at load. Every error is a :class:`ConfigError` that
names the field (``cost.R``) and says what was expected. Unknown keys are errors.

The cost is stored in the *standard form* of eq. (per_step_cost)::

    c_t = (1/n) sum_i gamma_i (|x_i - r_i|_Q + |u_i|_R) + |xbar - s_t|_Qbar + |ubar|_Rbar

A file may instead write Example 1's tracking-to-the-deep-state form
(``[cost] local_reference = "deep_state"``)::

    (1/n) sum_i gamma_i (|x_i - xbar|_Q + |u_i|_R) + |xbar - s_t|_Qbar + |ubar|_Rbar

which is converted exactly (see :func:`deep_state_reference_to_standard`).
"""

from __future__ import annotations

import dataclasses
import tomllib
from dataclasses import dataclass, field
from importlib import resources
from pathlib import Path
from typing import Any

import numpy as np

from deepteams.common.errors import ConfigError, DimensionError
from deepteams.common.model.attacks import Attack, apply_attacks, parse_attacks
from deepteams.common.model.parse import check_keys as _check_keys
from deepteams.common.model.parse import check_memory
from deepteams.common.model.parse import matrix as _matrix
from deepteams.common.model.parse import number as _float
from deepteams.common.model.parse import require_psd as _require_psd
from deepteams.common.model.parse import symmetric as _symmetric
from deepteams.common.model.parse import vector as _vector
from deepteams.common.model.parse import whole as _int
from deepteams.common.model.tables import TABLE_KEYS, Tables, parse_tables

__all__ = [
    "Attack",
    "Phase",
    "Constraints",
    "RHCSettings",
    "Scenario",
    "BUILTIN_SCENARIOS",
    "builtin_names",
    "load",
    "load_text",
    "from_dict",
    "deep_state_reference_to_standard",
]

BOUND_CONSTRUCTIONS = ("theorem2", "theorem3", "announced", "tight")
# Without rhc.bounds: the least conservative construction whose guarantee holds, tried in this
# order (docs/split.md, "The default"); sub-populations have the announced split as their best.
DEFAULT_ORDER = ("tight", "announced", "theorem2", "theorem3")
DEFAULT_LAMBDA = 0.3  # lambda when neither rhc.bounds nor rhc.lambda is given (docs/split.md)

_TOP_KEYS = {"name", "seed", "team", "dynamics", "cost", "agents", "constraints", "rhc", "attacks"}
# Tables of the generalizations of Section 4: parsed into typed records (common/model/tables.py).
_TOP_KEYS |= set(TABLE_KEYS)
_SECTION_KEYS = {
    "team": {"n", "T"},
    "dynamics": {"A", "B", "noise_std"},
    "cost": {"Q", "R", "Qbar", "Rbar", "s", "local_reference"},
    "agents": {"alpha", "gamma", "x0", "r"},
    "constraints": {
        "x_min", "x_max", "u_min", "u_max", "xbar_min", "xbar_max", "ubar_min", "ubar_max",
    },
    "rhc": {"H", "lambda", "bounds", "penalty", "rounds"},
}


@dataclass(frozen=True)
class Constraints:
    """Boxes of Problem 2; absent sides are +-inf. Shapes (d_x,) or (d_u,)."""

    x_min: np.ndarray
    x_max: np.ndarray
    u_min: np.ndarray
    u_max: np.ndarray
    xbar_min: np.ndarray
    xbar_max: np.ndarray
    ubar_min: np.ndarray
    ubar_max: np.ndarray


@dataclass(frozen=True)
class RHCSettings:
    """Receding-horizon settings: horizon H, split lambda of Theorems 2/3, bound construction.

    ``bounds`` is the construction in force (the file's, or the one chosen for it when the file
    has none: ``bounds_chosen``, docs/split.md "The default")."""

    H: int = 10
    lam: float = 0.5
    bounds: str = "theorem2"
    penalty: float = 1e4  # exact-penalty weight of the soft state constraints
    bounds_chosen: bool = False  # True: the file had no rhc.bounds, ``bounds`` was chosen at load
    rounds: int = 0  # coordination rounds per step (announced/tight, common/control/rounds.py)


@dataclass(frozen=True)
class Phase:
    """Factors in force from 0-based step ``start`` until the next phase (Section 5's slow scale)."""

    start: int
    alpha: np.ndarray  # (n,)
    gamma: np.ndarray  # (n,)
    Qbar: np.ndarray  # (d_x, d_x) standard-form deep-state weight for these factors


@dataclass(frozen=True)
class Scenario:
    """A validated scenario. Arrays are float64; shapes in the field comments."""

    name: str
    seed: int
    n: int
    T: int
    A: np.ndarray  # (d_x, d_x)
    B: np.ndarray  # (d_x, d_u)
    noise_std: float
    Q: np.ndarray  # (d_x, d_x), standard form
    R: np.ndarray  # (d_u, d_u)
    Qbar: np.ndarray  # (d_x, d_x), standard form (after any deep-state conversion)
    Rbar: np.ndarray  # (d_u, d_u)
    s: np.ndarray  # (T, d_x) global reference s_1..s_T
    qbar: np.ndarray  # (T, d_x): the global term is |xbar|_Qbar - 2 qbar_t' xbar + s_t' Qbar_input s_t
    alpha: np.ndarray  # (n,) influence factors in force (after static attacks/defences)
    gamma: np.ndarray  # (n,) local-cost importances
    x0: np.ndarray  # (n, d_x) initial states x_1
    r: np.ndarray  # (n, d_x) local references (constant in time)
    constraints: Constraints | None  # None: Problem 1 (unconstrained)
    rhc: RHCSettings
    attacks: tuple[Attack, ...] = ()
    local_reference: str = "standard"
    Qbar_input: np.ndarray | None = None  # Qbar as written in the file
    tables: Tables = field(default_factory=Tables)  # [[populations]], [features], [structural]
    phases: tuple[Phase, ...] = ()  # constant-factor phases; phases[0] is alpha, gamma, Qbar
    source: str = field(default="", repr=False)  # TOML text, for logs

    @property
    def d_x(self) -> int:
        return int(self.A.shape[0])

    @property
    def d_u(self) -> int:
        return int(self.B.shape[1])

    @property
    def constrained(self) -> bool:
        return self.constraints is not None

    @property
    def kind(self) -> str:
        """The team structure the file declares: "base", "populations" or "features"
        (deepteams.common.structures.KINDS)."""
        return self.tables.kind

    @property
    def attacked_agents(self) -> tuple[int, ...]:
        return tuple(sorted({i for a in self.attacks for i in a.agents}))

    def replace(self, **changes: Any) -> Scenario:
        return dataclasses.replace(self, **changes)

    @property
    def phase_starts(self) -> tuple[int, ...]:
        """0-based steps at which the factors change (the first is 0)."""
        return tuple(p.start for p in self.phases) if self.phases else (0,)

    def phase_index(self, k: int) -> int:
        starts = self.phase_starts
        return max(p for p in range(len(starts)) if starts[p] <= k)

    def for_phase(self, p: int) -> Scenario:
        """This scenario with the factors of phase p in force (for controllers and checks)."""
        if not self.phases:
            return self
        ph = self.phases[p]
        return dataclasses.replace(self, alpha=ph.alpha, gamma=ph.gamma, Qbar=ph.Qbar,
                                   phases=(dataclasses.replace(ph, start=0),))

    def segments(self) -> list[tuple[int, int, Scenario]]:
        """(first step, end step exclusive, scenario of that phase) covering 0..T."""
        starts = list(self.phase_starts) + [self.T]
        return [(starts[p], starts[p + 1], self.for_phase(p)) for p in range(len(starts) - 1)]


# ----------------------------------------------------------------------------- parsing helpers


MAX_RHC_ROUNDS = 1000  # coordination rounds per step a scenario may ask for (docs/split.md: 0-3)


def _per_agent(value: Any, field_name: str, n: int) -> np.ndarray:
    """One value, a list of n, or { value = v, agents = [[i, v_i], ...] } (a few exceptions)."""
    if isinstance(value, dict):
        _check_keys(value, {"value", "agents"}, field_name)
        v = np.full(n, _float(value.get("value", 1.0), f"{field_name}.value"))
        for k, pair in enumerate(value.get("agents", [])):
            where = f"{field_name}.agents[{k}]"
            if not (isinstance(pair, list) and len(pair) == 2 and isinstance(pair[0], int)
                    and 0 <= pair[0] < n):
                raise ConfigError(where, f"expected [agent id in 0..{n - 1}, value]")
            v[pair[0]] = _float(pair[1], where)
        return v
    return _vector(value, field_name, n)


def _sample_states(spec: Any, field_name: str, n: int, d: int, rng: np.random.Generator) -> np.ndarray:
    if isinstance(spec, dict):
        if len(spec) != 1:
            raise ConfigError(field_name, "a sampling table has exactly one key: uniform or normal")
        (kind, arg), = spec.items()
        if kind == "uniform":
            if not (isinstance(arg, list) and len(arg) == 2):
                raise ConfigError(f"{field_name}.uniform", "expected [[lo...], [hi...]]")
            lo = _vector(arg[0], f"{field_name}.uniform[0]", d)
            hi = _vector(arg[1], f"{field_name}.uniform[1]", d)
            if (hi < lo).any():
                raise ConfigError(f"{field_name}.uniform", "every hi must be >= its lo")
            return lo + (hi - lo) * rng.random((n, d))
        if kind == "normal":
            arg = _check_keys(arg, {"mean", "std"}, f"{field_name}.normal")
            mean = _vector(arg.get("mean", 0.0), f"{field_name}.normal.mean", d)
            std = _vector(arg.get("std", 1.0), f"{field_name}.normal.std", d)
            if (std < 0).any():
                raise ConfigError(f"{field_name}.normal.std", "must be >= 0")
            return mean + std * rng.standard_normal((n, d))
        raise ConfigError(f"{field_name}.{kind}", "unknown sampler; use uniform or normal")
    try:
        arr = np.array(spec, dtype=float) if isinstance(spec, list) else None
    except (TypeError, ValueError):  # ragged rows, or not numbers
        raise ConfigError(field_name, f"expected a list of {n} vectors of {d} numbers") from None
    if arr is None:
        raise ConfigError(field_name, f"expected a list of {n} vectors or a sampling table")
    if arr.shape != (n, d):
        raise DimensionError(field_name, (n, d), arr.shape)
    if not np.isfinite(arr).all():
        raise ConfigError(field_name, "entries must be finite numbers")
    return arr


def deep_state_reference_to_standard(
    Q: np.ndarray, Qbar: np.ndarray, alpha: np.ndarray, gamma: np.ndarray
) -> np.ndarray:
    """Quadratic weight of xbar after converting Example 1's cost (the paper's first Remark).

    With gamma_i = k alpha_i (k constant), expanding
    (1/n) sum_i gamma_i |x_i - xbar|_Q = (1/n) sum_i gamma_i |x_i|_Q - 2k |xbar|_Q + gammabar |xbar|_Q
    adds the pure quadratic (gammabar - 2k) |xbar|_Q, for any alphabar: the global term becomes
    |xbar|_{Qbar + (gammabar - 2k) Q} - 2 s' Qbar xbar + s' Qbar s (the linear term keeps Qbar).
    The Remark's (I-F)'Q(I-F) - Q is this weight at alphabar = 1 only.
    """
    nz = alpha != 0
    if not nz.any():
        raise ConfigError("agents.alpha", "at least one influence factor must be non-zero")
    ratios = gamma[nz] / alpha[nz]
    k = float(ratios.mean())
    if not np.allclose(ratios, k, rtol=1e-12, atol=0) or np.any(gamma[~nz] != 0):
        raise ConfigError(
            "cost.local_reference",
            '"deep_state" needs gamma proportional to alpha (for instance gamma = "alpha"); '
            "otherwise (1/n) sum gamma_i x_i is a second feature, not the deep state",
        )
    return Qbar + (float(gamma.mean()) - 2.0 * k) * Q


# ----------------------------------------------------------------------------- loading


def _parse(data: dict[str, Any], source: str, default_name: str) -> Scenario:
    _check_keys(data, _TOP_KEYS, "")
    for section, keys in _SECTION_KEYS.items():
        if section in data:
            _check_keys(data[section], keys, section)
    for required in ("team", "dynamics", "cost", "agents"):
        if required not in data:
            raise ConfigError(required, f"missing required table [{required}]")

    name = data.get("name", default_name)
    if not isinstance(name, str):
        raise ConfigError("name", "expected a string")
    seed = _int(data.get("seed", 0), "seed", 0)
    team = data["team"]
    for key in ("n", "T"):
        if key not in team:
            raise ConfigError(f"team.{key}", "required")
    n = _int(team["n"], "team.n", 1)
    T = _int(team["T"], "team.T", 1)
    # The per-agent and per-step arrays of a scenario (x0, r, factors; s and its linear terms).
    check_memory(8.0 * n * 16, "team.n", f"a team of {n} agents")
    check_memory(8.0 * T * 16, "team.T", f"a horizon of T = {T} steps")

    dyn = data["dynamics"]
    for key in ("A", "B"):
        if key not in dyn:
            raise ConfigError(f"dynamics.{key}", "required")
    A = _matrix(dyn["A"], "dynamics.A")
    if A.shape[0] != A.shape[1]:
        raise DimensionError("dynamics.A", "square (d_x, d_x)", A.shape)
    d_x = A.shape[0]
    B = _matrix(dyn["B"], "dynamics.B")
    if B.shape[0] != d_x:
        raise DimensionError("dynamics.B", f"({d_x}, d_u)", B.shape)
    d_u = B.shape[1]
    noise_std = _float(dyn.get("noise_std", 0.0), "dynamics.noise_std")
    if noise_std < 0:
        raise ConfigError("dynamics.noise_std", "must be >= 0")

    cost = data["cost"]
    for key in ("Q", "R", "Qbar"):
        if key not in cost:
            raise ConfigError(f"cost.{key}", "required")
    Q = _symmetric(_matrix(cost["Q"], "cost.Q", (d_x, d_x)), "cost.Q")
    R = _symmetric(_matrix(cost["R"], "cost.R", (d_u, d_u)), "cost.R")
    Qbar_in = _symmetric(_matrix(cost["Qbar"], "cost.Qbar", (d_x, d_x)), "cost.Qbar")
    Rbar = _symmetric(
        _matrix(cost.get("Rbar", np.zeros((d_u, d_u))), "cost.Rbar", (d_u, d_u)), "cost.Rbar"
    )
    if "s" not in cost:
        raise ConfigError("cost.s", "required: one vector, or T vectors")
    try:
        s_raw = np.array(cost["s"], dtype=float)
    except (TypeError, ValueError):  # a string, a table, ragged rows
        raise ConfigError("cost.s", f"expected one vector of {d_x} numbers, or T vectors") from None
    if s_raw.shape == (d_x,):
        s = np.tile(s_raw, (T, 1))
    elif s_raw.shape == (T, d_x):
        s = s_raw
    else:
        raise DimensionError("cost.s", f"({d_x},) or ({T}, {d_x})", s_raw.shape)
    if not np.isfinite(s).all():
        raise ConfigError("cost.s", "entries must be finite numbers")
    local_reference = cost.get("local_reference", "standard")
    if local_reference not in ("standard", "deep_state"):
        raise ConfigError("cost.local_reference", 'expected "standard" or "deep_state"')

    agents = data["agents"]
    rng = np.random.default_rng(seed)
    alpha0 = _per_agent(agents.get("alpha", 1.0), "agents.alpha", n)
    attacks = parse_attacks(data.get("attacks", []), n, T)
    gamma_raw = agents.get("gamma", "alpha")
    if isinstance(gamma_raw, str) and gamma_raw != "alpha":
        raise ConfigError("agents.gamma", 'expected a number, a list of n numbers, or "alpha"')
    gamma_fixed = None if gamma_raw == "alpha" else _per_agent(gamma_raw, "agents.gamma", n)
    # Phases of constant factors: attacks start and end on the slow time scale (Section 5).
    starts = sorted({1} | {a.start for a in attacks} | {a.end + 1 for a in attacks if a.end < T})
    phase_factors = []
    for t in starts:
        active = tuple(a for a in attacks if a.start <= t <= a.end)
        alpha_p, resolved = apply_attacks(alpha0, active)
        gamma_p = alpha_p.copy() if gamma_fixed is None else gamma_fixed
        if (gamma_p <= 0).any():
            i = int(np.argmax(gamma_p <= 0))
            raise ConfigError(
                "agents.gamma", f"every gamma_i must be > 0; agent {i} has {gamma_p[i]:g} from step "
                f"{t}" + (' (gamma = "alpha" with a zero or negative alpha: give gamma explicitly)'
                          if gamma_fixed is None else "")
            )
        phase_factors.append((t - 1, alpha_p, gamma_p))
    # Leader attacks name their agent (the largest base factor) once resolved.
    attacks = tuple(apply_attacks(alpha0, (a,))[1][0] for a in attacks)
    alpha, gamma = phase_factors[0][1], phase_factors[0][2]
    if "x0" not in agents:
        raise ConfigError("agents.x0", "required: n vectors or a sampling table")
    x0 = _sample_states(agents["x0"], "agents.x0", n, d_x, rng)
    r = (
        _sample_states(agents["r"], "agents.r", n, d_x, rng)
        if "r" in agents else np.zeros((n, d_x))
    )
    if local_reference == "deep_state" and "r" in agents:
        raise ConfigError(
            "agents.r", 'local references are the deep state when local_reference = "deep_state"'
        )
    qbar = s @ Qbar_in.T  # the conversion adds a pure quadratic in xbar: s keeps weight Qbar_in
    _require_psd(Q, "cost.Q", definite=False)
    _require_psd(R, "cost.R", definite=True)
    phases = []
    for start, alpha_p, gamma_p in phase_factors:
        if local_reference == "deep_state":
            Qbar_p = deep_state_reference_to_standard(Q, Qbar_in, alpha_p, gamma_p)
        else:
            Qbar_p = Qbar_in
        mu = float(np.mean(alpha_p**2 / gamma_p))
        when = f" from step {start + 1}" if start else ""
        if mu <= 0:
            raise ConfigError("agents.alpha", f"all influence factors are zero{when}: there is no deep state")
        # Assumption 1, for the exact decomposition (weights Q/mu + Qbar, R/mu + Rbar).
        _require_psd(Q / mu + Qbar_p, "cost.Qbar", definite=False,
                     what=f" as Q/mu + Qbar (mu = {mu:.6g}{when})")
        _require_psd(R / mu + Rbar, "cost.Rbar", definite=True,
                     what=f" as R/mu + Rbar (mu = {mu:.6g}{when})")
        phases.append(Phase(start=start, alpha=alpha_p, gamma=gamma_p, Qbar=Qbar_p))
    Qbar = phases[0].Qbar

    constraints = None
    if "constraints" in data:
        c = data["constraints"]
        dims = {"x": d_x, "u": d_u, "xbar": d_x, "ubar": d_u}
        vals = {}
        for key, d in dims.items():
            lo = _vector(c.get(f"{key}_min", -np.inf), f"constraints.{key}_min", d, allow_inf=True)
            hi = _vector(c.get(f"{key}_max", np.inf), f"constraints.{key}_max", d, allow_inf=True)
            if (lo > hi).any():
                raise ConfigError(f"constraints.{key}_min", f"must be <= constraints.{key}_max")
            vals[f"{key}_min"], vals[f"{key}_max"] = lo, hi
        constraints = Constraints(**vals)
        _check_initial_states(x0, alpha, constraints)

    rhc_raw = data.get("rhc", {})
    H = _int(rhc_raw.get("H", 10), "rhc.H", 1)
    chosen = "bounds" not in rhc_raw
    lam = _float(rhc_raw.get("lambda", DEFAULT_LAMBDA if chosen else 0.5), "rhc.lambda")
    if not 0.0 < lam < 1.0:
        raise ConfigError("rhc.lambda", f"expected a number in (0, 1), found {lam}")
    bounds = rhc_raw.get("bounds", DEFAULT_ORDER[0])
    if chosen and data.get("populations"):
        bounds = "tight"  # the sub-populations' own boxes, with the price (common/model/population_boxes.py)
    if bounds not in BOUND_CONSTRUCTIONS:
        raise ConfigError("rhc.bounds", f"expected one of {', '.join(BOUND_CONSTRUCTIONS)}")
    rounds = _int(rhc_raw.get("rounds", 0), "rhc.rounds", 0)
    if rounds > MAX_RHC_ROUNDS:  # each is a pass over every agent per step: 1e9 never ended
        raise ConfigError("rhc.rounds", f"expected 0..{MAX_RHC_ROUNDS} coordination rounds, found {rounds}")
    if rounds and bounds not in ("announced", "tight"):
        raise ConfigError("rhc.rounds", 'coordination rounds need bounds = "tight" or "announced"')
    penalty = _float(rhc_raw.get("penalty", 1e4), "rhc.penalty")
    if penalty <= 0:
        raise ConfigError("rhc.penalty", "must be > 0")

    scenario = Scenario(
        name=name, seed=seed, n=n, T=T, A=A, B=B, noise_std=noise_std, Q=Q, R=R, Qbar=Qbar,
        Rbar=Rbar, s=s, qbar=qbar, alpha=alpha, gamma=gamma, x0=x0, r=r, constraints=constraints,
        rhc=RHCSettings(H=H, lam=lam, bounds=bounds, penalty=penalty, bounds_chosen=chosen,
                        rounds=rounds),
        attacks=attacks,
        local_reference=local_reference, Qbar_input=Qbar_in, source=source,
        tables=parse_tables(data, n, T, d_x, d_u, A), phases=tuple(phases),
    )
    if constraints is not None:
        if chosen and not data.get("populations"):
            return _choose_bounds(scenario)
        # Deferred import: bounds depends on this module's dataclasses.
        from deepteams.common.control.bounds import check_guarantee

        for p in range(len(phases)):
            check_guarantee(scenario.for_phase(p), method="decomposed")
    return scenario


def _choose_bounds(scenario: Scenario) -> Scenario:
    """The first construction of DEFAULT_ORDER whose guarantee holds in every phase (the file
    has no rhc.bounds); the last one's error when none does."""
    from deepteams.common.control.bounds import check_guarantee

    error: ConfigError | None = None
    for bounds in DEFAULT_ORDER:
        candidate = scenario.replace(rhc=dataclasses.replace(scenario.rhc, bounds=bounds))
        try:
            for p in range(len(candidate.phase_starts)):
                check_guarantee(candidate.for_phase(p), method="decomposed")
        except ConfigError as exc:
            error = exc
            continue
        return candidate
    assert error is not None
    raise error


def _check_initial_states(x0: np.ndarray, alpha: np.ndarray, c: Constraints) -> None:
    bad = np.nonzero(((x0 < c.x_min) | (x0 > c.x_max)).any(axis=1))[0]
    if bad.size:
        i = int(bad[0])
        raise ConfigError(
            "agents.x0",
            f"agent {i} starts at {x0[i].tolist()}, outside [x_min, x_max] of Problem 2",
        )
    xbar = alpha @ x0 / x0.shape[0]
    if ((xbar < c.xbar_min) | (xbar > c.xbar_max)).any():
        raise ConfigError(
            "agents.x0", f"the initial deep state {xbar.tolist()} is outside [xbar_min, xbar_max]"
        )


def from_dict(data: dict[str, Any], *, name: str = "scenario") -> Scenario:
    """Validate a scenario given as the parsed TOML tables (for generated scenarios)."""
    return _parse(data, "", name)


def load_text(text: str, *, name: str = "scenario", overrides: dict[str, Any] | None = None) -> Scenario:
    """Parse TOML text. ``overrides`` maps dotted keys (``team.n``) to values."""
    try:
        data = tomllib.loads(text)
    except tomllib.TOMLDecodeError as exc:
        raise ConfigError("<file>", f"not valid TOML: {exc}") from exc
    for dotted, value in (overrides or {}).items():
        section, key = dotted.split(".")
        data.setdefault(section, {})[key] = value
    return _parse(data, text, name)


BUILTIN_SCENARIOS = (
    "example1",
    "example1-attacked",
    "example1-constrained",
    "example1-constrained-attacked",
)


def builtin_names() -> list[str]:
    return sorted(
        p.name[:-5] for p in resources.files("deepteams.scenarios").iterdir()
        if p.name.endswith(".toml")
    )


def load(path_or_name: str | Path, *, overrides: dict[str, Any] | None = None) -> Scenario:
    """Load a scenario from a TOML path or a built-in name (``example1``...)."""
    p = Path(path_or_name)
    if p.suffix == ".toml" or p.exists():
        try:
            text = p.read_text(encoding="utf-8")
        except OSError as exc:
            raise ConfigError("<file>", f"cannot read {p}: {exc.strerror}") from exc
        except UnicodeDecodeError:
            raise ConfigError("<file>", f"{p} is not a scenario (a TOML text file): it is not "
                                        "UTF-8 text") from None
        return load_text(text, name=p.stem, overrides=overrides)
    name = str(path_or_name)
    res = resources.files("deepteams.scenarios") / f"{name}.toml"
    if not res.is_file():
        raise ConfigError(
            "<scenario>",
            f"{name!r} is neither a file nor a built-in scenario; built-ins: "
            + ", ".join(builtin_names()),
        )
    return load_text(res.read_text(), name=name, overrides=overrides)
