"""Budget strategies: small pure rules over learning curves, and the one driver that runs them.

A strategy names the fractions at which it decides (`fractions`) and, at each, which datasets to stop (`stop`,
given every alive dataset's `Standing` there and the earlier standings of each, `history`). `drive` walks the rungs: it asks `observe(iteration, names)` for
the standings of the datasets still alive, applies the rule, and finally observes the survivors at the full
schedule. The live `rank --budget STRATEGY` (`orchestrator.results.budget.run_strategy`) observes by training and
evaluating the segments; `replay` (what `budget simulate` runs) observes by looking the points up in recorded
curves (`orchestrator.results.curves.CurveSet`). Both call `drive` with the same strategy object, so what a
replay says is what a run does.

Strategies:
- `full`: every fine-tune to the end.
- `topk` (k, f): every fine-tune to fraction f, then only the k best (by mean error at f) to the end.
- `halving` (eta, keep, rungs, confidence, level, n_boot, seed): successive halving. At each rung
  K = max(keep, ceil(alive / eta)); with `confidence` (the default, and what `rank --budget halving` runs) only
  the datasets whose mean is worse than the K-th best's with paired-bootstrap confidence `level` are stopped
  (a dataset without per-image values cannot be shown worse and is kept); without it, every dataset below the
  K-th is stopped. Rungs: the given fractions, else the recorded ones below 1 (`evaluation.at`), else 1/eta², 1/eta.
- `extrapolate` (eta, keep, rungs, min_points): as plain halving, but ranking the alive datasets by their final
  error predicted from the points seen so far (a power law per dataset, `power_law_final`), which can keep a
  slow starter that halving drops; no decision until every alive dataset has `min_points` points.
- `hyperband` (eta, keep, rungs, confidence=no, ...): a halving bracket starting at each rung; each dataset ends at
  the furthest point any bracket took it to (replay only for now: the live run drives one bracket after another).
- `asha` (eta, keep, rungs): asynchronous successive halving (`drive_async`): no slot waits for a rung to fill;
  a dataset that finished a rung is promoted as soon as it is in the top floor(n / eta) of the n datasets that
  have finished that rung so far; once no further dataset can reach the rung, the synchronous rule's
  K = max(keep, ceil(n / eta)) promotes the rest of the top. Its decisions depend on the order in which datasets
  finish, which `drive_async` takes from a schedule on `slots` slots where a segment's time is its iterations.
Make-span: `drive` and `drive_async` also schedule what they train on `slots` slots, a segment taking time equal
to its iterations (an idealisation: evaluation, start-up and queue waits are not counted): a synchronous strategy
waits at each rung for every dataset it runs there (its segments placed longest first, each on the slot free
earliest); ASHA fills a free slot at once. `Outcome.makespan` is in iterations (of one fine-tune's schedule).
Compute is iterations × batch summed over the fine-tunes, against every fine-tune's full schedule. A dataset
stopped early ranks below every dataset that ran further (`budget_ranking`).
"""
from __future__ import annotations

import math
from dataclasses import dataclass, field
from typing import Callable, Mapping, Sequence

import numpy as np

from orchestrator.planning.segments import segment_iterations
from orchestrator.results.curves import CurveSet, Standing, mean_curves
from orchestrator.results.ranking import Candidate, rank
from orchestrator.stats import kendall_tau, replicate_means
from orchestrator.stats import noise_ceiling as stats_noise_ceiling
from stereo.errors import StereoError


# ------------------------------------------------------------------------------------------------ the rules

def keep_count(alive: int, keep: int, eta: float) -> int:
    """K, the rank a dataset must be confidently worse than to be stopped: max(keep, ceil(alive / eta))."""
    return max(int(keep), math.ceil(alive / eta))


def _scored(standings: Sequence[Standing], benchmarks: Sequence[str]) -> list[Standing]:
    """The standings with a mean, best first (ties by name)."""
    return sorted((s for s in standings if s.mean(benchmarks) is not None),
                  key=lambda s: (s.mean(benchmarks), s.dataset))


def halving_step(standings: Sequence[Standing], benchmarks: Sequence[str], *, keep: int = 3, eta: float = 3.0,
                 n_boot: int = 1000, seed: int = 0, level: float = 0.95) -> list[str]:
    """The datasets to stop at this rung: those whose mean is worse than the K-th best's with confidence `level`
    (the paired bootstrap difference's lower bound is above zero). Datasets without per-image metrics on every
    benchmark cannot be shown worse and are kept."""
    scored = _scored(standings, benchmarks)
    k = keep_count(len(scored), keep, eta)
    if len(scored) <= k:
        return []
    total, complete, _ = replicate_means(scored, list(benchmarks), n_boot=n_boot, seed=seed, level=level)
    ref = k - 1
    stopped = []
    for i in range(k, len(scored)):
        if not (complete[i] and complete[ref]):
            continue
        diff = total[i] - total[ref]
        if np.isfinite(diff).any() and np.nanpercentile(diff, 100 * (1 - level) / 2) > 0:
            stopped.append(scored[i].dataset)
    return stopped


def halving_fractions(recorded: Sequence[float], eta: float) -> list[float]:
    """The fractions at which halving decides: the recorded (configured) ones below 1, else 1/eta² and 1/eta."""
    configured = sorted(f for f in recorded if f < 1)
    return configured or [eta ** -2, eta ** -1]


@dataclass
class Full:
    name = "full"

    def fractions(self, recorded: Sequence[float]) -> list[float]:
        return []

    def keep_at(self, alive: int) -> int:
        return alive

    def stop(self, standings: Sequence[Standing], benchmarks: Sequence[str], history=None) -> list[str]:
        return []


@dataclass
class TopK:
    """Train all to fraction `f` (default: the smallest recorded), finish the `k` best."""

    k: int = 3
    f: float | None = None
    name = "topk"

    def fractions(self, recorded: Sequence[float]) -> list[float]:
        if self.f is not None:
            return [self.f]
        below = sorted(x for x in recorded if x < 1)
        if not below:
            raise StereoError("topk needs a fraction: give topk:f=F or curves recorded below the full schedule")
        return below[:1]

    def keep_at(self, alive: int) -> int:
        return min(alive, self.k)

    def stop(self, standings: Sequence[Standing], benchmarks: Sequence[str], history=None) -> list[str]:
        return [s.dataset for s in _scored(standings, benchmarks)[self.k:]]


@dataclass
class Halving:
    """Successive halving (see the module docstring); `confidence` False: the plain rule."""

    eta: float = 3.0
    keep: int = 3
    rungs: tuple[float, ...] | None = None
    confidence: bool = True
    level: float = 0.95
    n_boot: int = 1000
    seed: int = 0
    name = "halving"

    def fractions(self, recorded: Sequence[float]) -> list[float]:
        return list(self.rungs) if self.rungs else halving_fractions(recorded, self.eta)

    def keep_at(self, alive: int) -> int:
        return keep_count(alive, self.keep, self.eta)

    def stop(self, standings: Sequence[Standing], benchmarks: Sequence[str], history=None) -> list[str]:
        if self.confidence:
            return halving_step(standings, benchmarks, keep=self.keep, eta=self.eta, n_boot=self.n_boot,
                                seed=self.seed, level=self.level)
        scored = _scored(standings, benchmarks)
        return [s.dataset for s in scored[keep_count(len(scored), self.keep, self.eta):]]


def power_law_final(points: Sequence[tuple[int, float]], iters: int) -> float:
    """The error predicted at `iters` from (iteration, error) points by a power law y = a + b·n^(-c), clamped at
    0: one point predicts itself; two fix c = 1 (a and b exact); three or more fit c on a grid of 0.05..3 by
    least squares (a and b linear for each c)."""
    pts = sorted((float(n), float(y)) for n, y in points)
    if len(pts) == 1:
        return pts[0][1]
    n = np.array([p[0] for p in pts])
    y = np.array([p[1] for p in pts])
    best = None
    for c in ([1.0] if len(pts) == 2 else np.arange(0.05, 3.0001, 0.05)):
        design = np.stack([np.ones_like(n), n ** -c], axis=1)
        coef, *_ = np.linalg.lstsq(design, y, rcond=None)
        sse = float(np.sum((design @ coef - y) ** 2))
        if best is None or sse < best[0] - 1e-12:
            best = (sse, c, coef)
    _, c, (a, b) = best
    return max(0.0, float(a + b * float(iters) ** -c))


@dataclass
class Extrapolate:
    """Curve extrapolation (Domhan et al.'s idea, our own small form): at each rung, predict every alive
    dataset's final mean error from the points it has been evaluated at so far (`power_law_final`) and stop
    those ranked below K = max(keep, ceil(alive / eta)) by the prediction. No decision before every alive
    dataset has `min_points` points (one point says nothing about the slope)."""

    eta: float = 3.0
    keep: int = 3
    rungs: tuple[float, ...] | None = None
    min_points: int = 2
    name = "extrapolate"

    def fractions(self, recorded: Sequence[float]) -> list[float]:
        return list(self.rungs) if self.rungs else halving_fractions(recorded, self.eta)

    def keep_at(self, alive: int) -> int:
        return keep_count(alive, self.keep, self.eta)

    def predictions(self, standings: Sequence[Standing], benchmarks: Sequence[str], history) -> dict[str, float]:
        out = {}
        for s in standings:
            seen = [h for h in (history or {}).get(s.dataset, []) if h.iteration < s.iteration] + [s]
            points = [(h.iteration, h.mean(benchmarks)) for h in seen if h.mean(benchmarks) is not None]
            if len(points) >= self.min_points:
                out[s.dataset] = power_law_final(points, s.iters)
        return out

    def stop(self, standings: Sequence[Standing], benchmarks: Sequence[str], history=None) -> list[str]:
        scored = [s for s in standings if s.mean(benchmarks) is not None]
        predicted = self.predictions(scored, benchmarks, history)
        if len(predicted) < len(scored):
            return []
        order = sorted(predicted, key=lambda d: (predicted[d], d))
        return order[keep_count(len(order), self.keep, self.eta):]


@dataclass
class Hyperband:
    """Hyperband's hedge over how early the order settles, for a fixed set of candidates: one successive-halving
    bracket starting at each rung (bracket b skips the first b rungs; the bracket that would train everything
    fully is left out, it is `full`). Every bracket ranks every dataset; a dataset ends at the furthest point any
    bracket trained it to (segments are shared by key, so compute is each dataset's furthest iteration)."""

    eta: float = 3.0
    keep: int = 3
    rungs: tuple[float, ...] | None = None
    confidence: bool = False
    level: float = 0.95
    n_boot: int = 1000
    seed: int = 0
    name = "hyperband"

    def fractions(self, recorded: Sequence[float]) -> list[float]:
        """Every rung any bracket decides at."""
        return list(self.rungs) if self.rungs else halving_fractions(recorded, self.eta)

    def brackets(self, recorded: Sequence[float]) -> list[Halving]:
        fractions = self.fractions(recorded)
        return [Halving(eta=self.eta, keep=self.keep, rungs=tuple(fractions[b:]), confidence=self.confidence,
                        level=self.level, n_boot=self.n_boot, seed=self.seed) for b in range(len(fractions))]


@dataclass
class Asha:
    """Asynchronous successive halving (Li et al., MLSys 2020) over a fixed set of datasets, driven by
    `drive_async` (see the module docstring): `promotable(n, closed)` is how many of the n datasets that finished
    a rung may go on from it."""

    eta: float = 3.0
    keep: int = 3
    rungs: tuple[float, ...] | None = None
    name = "asha"

    def fractions(self, recorded: Sequence[float]) -> list[float]:
        return list(self.rungs) if self.rungs else halving_fractions(recorded, self.eta)

    def keep_at(self, alive: int) -> int:
        return keep_count(alive, self.keep, self.eta)

    def promotable(self, n: int, closed: bool) -> int:
        """While datasets may still reach the rung: floor(n / eta) (ASHA's rule); once none can: the synchronous
        K = max(keep, ceil(n / eta)), so that no fewer go on than synchronous halving would let."""
        return min(n, keep_count(n, self.keep, self.eta)) if closed else int(math.floor(n / self.eta + 1e-9))


#: what `budget simulate` and the report's frontier replay when not told otherwise
DEFAULT_SPECS = ("full", "topk", "halving", "halving:confidence=no", "extrapolate", "hyperband", "asha")

STRATEGIES = {"full": Full, "topk": TopK, "halving": Halving, "extrapolate": Extrapolate, "hyperband": Hyperband,
              "asha": Asha}
_PARAMS = {"full": {}, "topk": {"k": int, "f": float},
           "halving": {"eta": float, "keep": int, "rungs": "fractions", "confidence": "bool", "level": float,
                       "n_boot": int, "seed": int},
           "extrapolate": {"eta": float, "keep": int, "rungs": "fractions", "min_points": int},
           "hyperband": {"eta": float, "keep": int, "rungs": "fractions", "confidence": "bool", "level": float,
                         "n_boot": int, "seed": int},
           "asha": {"eta": float, "keep": int, "rungs": "fractions"}}


def parse_strategy(text: str):
    """A strategy from `NAME[:key=value,...]` (`halving:eta=2,keep=4,confidence=no`, `topk:k=3,f=0.1`,
    `halving:rungs=0.1/0.33`). Unknown names or parameters and bad values raise StereoError naming them."""
    name, _, rest = text.strip().partition(":")
    if name not in STRATEGIES:
        raise StereoError(f"unknown strategy {name!r} in {text!r} (known: {', '.join(STRATEGIES)})")
    allowed = _PARAMS[name]
    kwargs, unknown = {}, []
    for item in filter(None, (p.strip() for p in rest.split(","))):
        key, eq, value = item.partition("=")
        key = key.strip()
        if key not in allowed:
            unknown.append(key)
            continue
        if not eq:
            raise StereoError(f"strategy {text!r}: parameter {key!r} needs a value ({key}=...)")
        kind = allowed[key]
        try:
            if kind == "bool":
                if value.lower() not in ("yes", "no", "true", "false", "1", "0"):
                    raise ValueError(value)
                kwargs[key] = value.lower() in ("yes", "true", "1")
            elif kind == "fractions":
                kwargs[key] = tuple(sorted(float(v) for v in value.split("/")))
            else:
                kwargs[key] = kind(value)
        except ValueError:
            raise StereoError(f"strategy {text!r}: {key}={value!r} is not a valid value") from None
    if unknown:
        known = ", ".join(allowed) or "none"
        raise StereoError(f"strategy {text!r}: unknown parameter(s) {', '.join(unknown)} "
                          f"({name} takes: {known})")
    strategy = STRATEGIES[name](**kwargs)
    _check(strategy, text)
    return strategy


def _check(strategy, text: str) -> None:
    bad = []
    if isinstance(strategy, (Extrapolate, Asha)):
        if strategy.eta <= 1:
            bad.append("eta must be > 1")
        if strategy.keep < 1:
            bad.append("keep must be >= 1")
        if getattr(strategy, "min_points", 1) < 1:
            bad.append("min_points must be >= 1")
        if strategy.rungs and not all(0 < f < 1 for f in strategy.rungs):
            bad.append("rungs must be fractions in (0, 1)")
    if isinstance(strategy, (Halving, Hyperband)):
        if strategy.eta <= 1:
            bad.append("eta must be > 1")
        if strategy.keep < 1:
            bad.append("keep must be >= 1")
        if not 0 < strategy.level < 1:
            bad.append("level must be in (0, 1)")
        if strategy.rungs and not all(0 < f < 1 for f in strategy.rungs):
            bad.append("rungs must be fractions in (0, 1)")
    if isinstance(strategy, TopK):
        if strategy.k < 1:
            bad.append("k must be >= 1")
        if strategy.f is not None and not 0 < strategy.f < 1:
            bad.append("f must be in (0, 1)")
    if bad:
        raise StereoError(f"strategy {text!r}: {'; '.join(bad)}")


# ------------------------------------------------------------------------------------------------ the driver

@dataclass
class Outcome:
    """What a strategy did: the final standing of each dataset (where it stopped), the rung decisions, and the
    make-span of its schedule on the slots it was driven with (in iterations)."""

    strategy: str
    final: list[Standing]
    steps: list[dict] = field(default_factory=list)
    makespan: float = 0.0
    slots: int = 1

    @property
    def reached(self) -> dict[str, int]:
        return {s.dataset: s.iteration for s in self.final}


class _Clock:
    """The schedule of a synchronous strategy: each `batch` of segments starts when the previous one ended (the
    rung's barrier), placed longest first on the slot free earliest; a segment resumes from the furthest point
    its dataset was trained to (Hyperband's brackets share segments), so it takes n - trained iterations."""

    def __init__(self, slots: int):
        self.slots, self.time, self.trained = max(1, int(slots)), 0.0, {}

    def batch(self, n: int, names: Sequence[str]) -> None:
        lengths = sorted((max(0, n - self.trained.get(d, 0)) for d in names), reverse=True)
        free = [self.time] * self.slots
        for length in lengths:
            i = free.index(min(free))
            free[i] += length
        self.time = max([self.time] + free)
        for d in names:
            self.trained[d] = max(self.trained.get(d, 0), n)


def drive(strategy, datasets: Sequence[str], iters: int, benchmarks: Sequence[str],
          observe: Callable[[int, list[str]], list[Standing]], recorded: Sequence[float] = (), *,
          slots: int = 1, _clock: _Clock | None = None) -> Outcome:
    """Run `strategy` over `datasets` (see the module docstring). A standing with an `error` (its training or
    evaluation failed) ends that dataset where it is. `recorded`: the fractions evaluated (configured). A strategy
    with `brackets` (Hyperband) is driven bracket by bracket; each dataset ends at its furthest point. An
    asynchronous one (with `promotable`: ASHA) is driven by `drive_async`. `slots`: for the make-span."""
    if hasattr(strategy, "promotable"):
        return drive_async(strategy, datasets, iters, benchmarks, observe, recorded, slots=slots)
    clock = _clock or _Clock(slots)
    if hasattr(strategy, "brackets"):
        outcomes = [drive(b, datasets, iters, benchmarks, observe, recorded, _clock=clock)
                    for b in strategy.brackets(recorded)]
        furthest = {d: max((o.final[i] for o in outcomes), key=lambda s: s.iteration)
                    for i, d in enumerate(datasets)}
        steps = [dict(step, bracket=b) for b, o in enumerate(outcomes) for step in o.steps]
        return Outcome(strategy=strategy.name, final=[furthest[d] for d in datasets], steps=steps,
                       makespan=clock.time, slots=clock.slots)
    alive = list(datasets)
    final: dict[str, Standing] = {}
    history: dict[str, list[Standing]] = {}
    steps = []
    for n in segment_iterations(strategy.fractions(recorded), iters):
        standings = observe(n, list(alive))
        clock.batch(n, alive)
        broken = {s.dataset for s in standings if s.error}
        stopped = strategy.stop([s for s in standings if not s.error], benchmarks, history)
        for s in standings:
            history.setdefault(s.dataset, []).append(s)
        for s in standings:
            if s.error or s.dataset in stopped:
                final[s.dataset] = s
        steps.append({"iteration": n, "fraction": n / iters, "alive": list(alive),
                      "k": strategy.keep_at(len(alive) - len(broken)), "stopped": list(stopped),
                      "failed": sorted(broken)})
        alive = [d for d in alive if d not in stopped and d not in broken]
    if alive:
        for s in observe(iters, list(alive)):
            final[s.dataset] = s
        clock.batch(iters, alive)
    return Outcome(strategy=strategy.name, final=[final[d] for d in datasets], steps=steps, makespan=clock.time,
                   slots=clock.slots)


def drive_async(strategy, datasets: Sequence[str], iters: int, benchmarks: Sequence[str],
                observe: Callable[[int, list[str]], list[Standing]], recorded: Sequence[float] = (), *,
                slots: int = 1) -> Outcome:
    """ASHA's walk: `slots` slots, each running one segment at a time (a dataset from one rung to the next, taking
    its iterations as time). Whenever slots are free (after every dataset finishing at that moment is recorded),
    each takes the best promotable dataset of the highest rung that has one (`strategy.promotable`), else starts
    the next dataset (in `datasets` order) at the first rung, else idles. A rung is closed when every dataset has
    started and none is running at or below it and no rung below it has one left to promote.

    The decisions depend only on the standings of the segments finished before them, so `observe` may be asked
    early: when a result is needed, every running segment not yet observed is observed with it (grouped by
    iteration), which lets a live run train them side by side."""
    levels = segment_iterations(strategy.fractions(recorded), iters) + [int(iters)]
    top = len(levels) - 1
    slots = max(1, int(slots))
    order = list(datasets)
    done: dict[str, dict[int, Standing]] = {d: {} for d in order}
    promoted: set[tuple[str, int]] = set()
    broken: set[str] = set()
    known: dict[tuple[str, int], Standing] = {}
    running: list[tuple[float, int, str, int]] = []          # (finish, sequence, dataset, rung)
    state = {"started": 0, "seq": 0}
    t = 0.0

    def finished(r: int) -> list[Standing]:
        return _scored([done[d][r] for d in order if r in done[d] and not done[d][r].error], benchmarks)

    def closed(r: int) -> bool:
        if state["started"] < len(order) or any(rr <= r for *_, rr in running):
            return False
        return all(closed(q) and not candidates(q) for q in range(r))

    def candidates(r: int) -> list[str]:
        if r >= top:
            return []
        ranked = finished(r)
        k = strategy.promotable(len(ranked), closed(r))
        return [s.dataset for s in ranked[:k] if (s.dataset, r) not in promoted]

    def start(d: str, r: int) -> None:
        length = levels[r] - (levels[r - 1] if r else 0)
        running.append((t + length, state["seq"], d, r))
        state["seq"] += 1

    while True:
        while len(running) < slots:
            job = None
            for r in reversed(range(top)):
                c = candidates(r)
                if c:
                    promoted.add((c[0], r))
                    job = (c[0], r + 1)
                    break
            if job is None and state["started"] < len(order):
                job = (order[state["started"]], 0)
                state["started"] += 1
            if job is None:
                break
            start(*job)
        if not running:
            break
        running.sort()
        t = running[0][0]
        now = [j for j in running if j[0] == t]
        running = [j for j in running if j[0] != t]
        pending = [(d, r) for *_, d, r in now + running if (d, r) not in known]
        if any((d, r) not in known for *_, d, r in now):
            for n in sorted({levels[r] for _, r in pending}):
                names = [d for d, r in pending if levels[r] == n]
                for s in observe(n, names):
                    known[(s.dataset, levels.index(n))] = s
        for *_, d, r in now:
            done[d][r] = known[(d, r)]
            if done[d][r].error:
                broken.add(d)
    steps = []
    for r in range(top):
        reached = [d for d in order if r in done[d]]
        if not reached:
            continue
        failed = sorted(d for d in reached if done[d][r].error)
        went_on = [d for d in reached if (d, r) in promoted]
        steps.append({"iteration": levels[r], "fraction": levels[r] / iters, "alive": reached,
                      "k": len(went_on), "stopped": [d for d in reached if d not in went_on and d not in failed],
                      "failed": failed})
    final = [done[d][max(done[d])] for d in order]
    return Outcome(strategy=strategy.name, final=final, steps=steps, makespan=t, slots=slots)


def budget_ranking(standings: Sequence[Standing], benchmarks: Sequence[str]) -> tuple[list[dict], list[dict]]:
    """(entries, failures): datasets that ran further first; within one iteration, by mean (ties by name).
    Each entry carries `fraction_reached` and `iteration`; a standing over seed replicates (`replicates`) gives
    its entry each replicate's mean and their spread, as the full ranking's entries have."""
    entries, failures = [], []
    for iteration in sorted({s.iteration for s in standings}, reverse=True):
        group = [s for s in standings if s.iteration == iteration]
        ranked, failed = rank([Candidate(dataset=s.dataset, label=s.label, node=s.node, metrics=s.metrics,
                                         error=s.error, replicates=tuple(
                                             Candidate(dataset=r.dataset, label=r.label, node=r.node,
                                                       metrics=r.metrics, error=r.error) for r in s.replicates))
                               for s in group], benchmarks)
        by_name = {s.dataset: s for s in group}
        for e in ranked:
            s = by_name[e["dataset"]]
            entries.append(dict(e, rank=len(entries) + 1, fraction_reached=s.fraction, iteration=s.iteration))
        failures += [dict(f, fraction_reached=by_name[f["dataset"]].fraction) for f in failed]
    return entries, failures


def budget_figures(strategy: str, reached: Mapping[str, int], iters: int, batch: int, replicates: int = 1) -> dict:
    """Compute spent against the full budget: iterations × batch size summed over the fine-tunes, each of its
    `replicates` seed replicates counted (against the full ranking with as many; the key is there from 2)."""
    n = max(1, int(replicates))
    spent = sum(int(x) for x in reached.values()) * int(batch) * n
    full = len(reached) * int(iters) * int(batch) * n
    out = {"strategy": strategy, "iterations_spent": spent, "iterations_full": full,
           "fraction": spent / full if full else 1.0}
    return dict(out, replicates=n) if n > 1 else out


def fidelity(order: Sequence[str], reference: Sequence[str], k: int) -> dict:
    """How the budget ranking `order` compares with the full ranking `reference` (both best first)."""
    k = min(k, len(reference))
    return {"kendall_tau": kendall_tau(order, reference), "top_k": k,
            "top_k_identical": list(order[:k]) == list(reference[:k]),
            "top_k_overlap": len(set(order[:k]) & set(reference[:k])), "full_order": list(reference)}


# ------------------------------------------------------------------------------------------------ replay

def replay(strategy, curves: CurveSet, slots: int = 1) -> Outcome:
    """`strategy` driven on recorded curves: each observation is the recorded point (never trains)."""
    def observe(n: int, names: list[str]) -> list[Standing]:
        return [curves.at(d, n) for d in names]
    return drive(strategy, curves.datasets, curves.iters, curves.benchmarks, observe, curves.fractions(),
                 slots=slots)


def _interval(values: list[float]) -> dict:
    finite = [v for v in values if v is not None and math.isfinite(v)]
    if not finite:
        return {"mean": None, "interval": None, "n": 0}
    lo, hi = (np.percentile(finite, [2.5, 97.5]).tolist() if len(finite) > 1 else (None, None))
    return {"mean": float(np.mean(finite)), "interval": None if lo is None else [lo, hi], "n": len(finite)}


def reference_means(curve_sets: Sequence[CurveSet], replicate: int) -> tuple[dict[str, float], str]:
    """The full-budget mean error of each dataset that a replay of `replicate` is scored against: the mean over
    the other replicates' final points where there are others, else the replicate's own (and which one)."""
    others = [c for c in curve_sets if c.replicate != replicate] or \
        [c for c in curve_sets if c.replicate == replicate]
    kind = "other replicates" if any(c.replicate != replicate for c in curve_sets) else "same replicate"
    out: dict[str, list[float]] = {}
    for c in others:
        for s in c.final():
            m = s.mean(c.benchmarks)
            if m is not None:
                out.setdefault(s.dataset, []).append(m)
    return {d: float(np.mean(v)) for d, v in out.items()}, kind


def full_makespan(datasets: int, iters: int, slots: int) -> float:
    """The full ranking's make-span on `slots` slots (every fine-tune whole, longest first): ceil(m / N) x iters."""
    clock = _Clock(slots)
    clock.batch(int(iters), [str(i) for i in range(int(datasets))])
    return clock.time


def ceiling_entry(nc: dict, source: str) -> dict:
    """A `stats.noise_ceiling` in the shape of the strategies' figures (what `simulate`, the report's frontier
    and `budget simulate` show): tau's mean over the splits with their range as its interval, the top-k
    agreement as recall; the measure itself under "measure"."""
    return {"kendall_tau": {"mean": nc["kendall_tau"], "interval": list(nc.get("kendall_tau_range") or []) or None,
                            "n": nc.get("splits")},
            "top_k_recall": {"mean": nc.get("top_k_agreement"), "interval": None, "n": nc.get("splits")},
            "replicates": nc.get("replicates"), "source": source, "measure": dict(nc)}


def curves_noise_ceiling(curve_sets: Sequence[CurveSet], *, top: int = 3) -> dict | None:
    """What a second full run agrees with: `stats.noise_ceiling` (the one definition, what `rank` stores: the
    full rankings of disjoint halves of the replicates compared) of each dataset's final mean error per
    replicate, as `ceiling_entry`. None with fewer than two replicates (or two datasets with every final)."""
    sets = sorted(curve_sets, key=lambda c: c.replicate)
    if len({c.replicate for c in sets}) < 2:
        return None
    means: dict[str, list[float | None]] = {d: [] for d in sets[0].datasets}
    for c in sets:
        finals = {d: c.points[d][c.iters].mean(c.benchmarks) for d in c.datasets if c.iters in c.points.get(d, {})}
        for d in means:
            means[d].append(finals.get(d))
    nc = stats_noise_ceiling(means, top=top)
    if nc is None:
        return None
    rule = ("replicate 0 against 1" if nc["replicates"] == 2 else
            f"{nc['splits']} {'' if nc['split_rule'] == 'all' else 'random '}splits into halves of {nc['half']}")
    return ceiling_entry(nc, f"the recorded curves' {nc['replicates']} replicates: full rankings of disjoint "
                             f"replicate halves ({rule}; range over the splits)")


def simulate(strategies: Sequence[tuple[str, object]], curve_sets: Sequence[CurveSet], *, top: int = 3,
             slots: int = 1) -> dict:
    """Replay every strategy on every replicate; per strategy its compute, its make-span on `slots` slots (in
    iterations and against the full ranking's), ranking (per replicate) and fidelity against the full ranking
    (Kendall's tau, top-`top` recall, regret), as mean and 95 % interval over replicates; and the noise ceiling
    (`curves_noise_ceiling`: `stats.noise_ceiling`) where there are several replicates."""
    out = []
    kinds = set()
    means = mean_curves(curve_sets) if len({c.replicate for c in curve_sets}) > 1 else None
    for spec, strategy in strategies:
        per = []
        for c in curve_sets:
            outcome = replay(strategy, c, slots=slots)
            span_full = full_makespan(len(c.datasets), c.iters, slots)
            entries, failures = budget_ranking(outcome.final, c.benchmarks)
            order = [e["dataset"] for e in entries]
            ref_means, kind = reference_means(curve_sets, c.replicate)
            kinds.add(kind)
            reference = sorted(ref_means, key=lambda d: (ref_means[d], d))
            k = min(top, len(reference))
            best = ref_means[reference[0]] if reference else None
            per.append({"replicate": c.replicate, "ranking": order, "failed": [f["dataset"] for f in failures],
                        "reached": outcome.reached, "rungs": outcome.steps,
                        "budget": budget_figures(spec, outcome.reached, c.iters, c.batch),
                        "makespan": outcome.makespan, "makespan_fraction": outcome.makespan / span_full,
                        "kendall_tau": kendall_tau(order, reference),
                        "top_k_recall": len(set(order[:k]) & set(reference[:k])) / k if k else None,
                        "regret": (ref_means[order[0]] - best) if order and order[0] in ref_means else None})
        out.append({"strategy": spec, "name": strategy.name, "params": _params(strategy),
                    "compute_fraction": _interval([p["budget"]["fraction"] for p in per]),
                    "kendall_tau": _interval([p["kendall_tau"] for p in per]),
                    "top_k_recall": _interval([p["top_k_recall"] for p in per]),
                    "regret": _interval([p["regret"] for p in per]),
                    "makespan": _interval([p["makespan"] for p in per]),
                    "makespan_fraction": _interval([p["makespan_fraction"] for p in per]), "replicates": per})
        if means is not None:
            out[-1]["over_replicates"] = replay_over_replicates(spec, strategy, means, len(curve_sets), top=top,
                                                                slots=slots)
    return {"top_k": top, "slots": int(slots), "replicates": sorted({c.replicate for c in curve_sets}),
            "reference": " / ".join(sorted(kinds)), "noise_ceiling": curves_noise_ceiling(curve_sets, top=top),
            "strategies": out}


def replay_over_replicates(spec: str, strategy, means: CurveSet, replicates: int, *, top: int = 3,
                           slots: int = 1) -> dict:
    """`strategy` replayed on the replicate means (`curves.mean_curves`): what `rank --budget SPEC` decides with
    `replicates: N` (every replicate trained to each rung, the decision on their mean) — its ranking, rungs,
    compute (all N replicates counted), make-span, and its fidelity to the full ranking of the same replicates'
    means (what the live run's "fidelity" reports; not an independent measure: the strategies' `kendall_tau`
    is)."""
    outcome = replay(strategy, means, slots=slots)
    entries, failures = budget_ranking(outcome.final, means.benchmarks)
    order = [e["dataset"] for e in entries]
    full, _ = budget_ranking(means.final(), means.benchmarks)
    return {"replicates": int(replicates), "ranking": order, "failed": [f["dataset"] for f in failures],
            "reached": outcome.reached, "rungs": outcome.steps,
            "budget": budget_figures(spec, outcome.reached, means.iters, means.batch, replicates),
            "makespan": outcome.makespan,
            "makespan_fraction": outcome.makespan / full_makespan(len(means.datasets), means.iters, slots),
            "fidelity": fidelity(order, [e["dataset"] for e in full], top)}


def _params(strategy) -> dict:
    return {k: (list(v) if isinstance(v, tuple) else v) for k, v in vars(strategy).items()}
