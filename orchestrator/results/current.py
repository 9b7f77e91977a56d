"""The results that belong to the current configuration: one function, `current_results`, read by `rank`, `mix`,
`export` and `report`, so that all four show the same numbers.

Why one function: the store keeps every result ever computed (older schedules, other metrics, removed
datasets); a command must show only those whose node keys the current configuration plans. Headline values
are read from each evaluation's stored metrics by the metric the configuration names now, so changing a
benchmark's `metric` re-ranks without evaluating again. The ranking that counts is the latest stored one made
from the current fine-tune nodes with the current metric and protocol per benchmark (`ranking_problem` says
why the latest one is not); the mixes are those planned from the ranking snapshot the mix runs were built from.
"""
from __future__ import annotations

import sys
from dataclasses import dataclass, field
from typing import Any

from orchestrator.config import ConfigError, ExperimentConfig
from orchestrator.planning.earlier import adopt_earlier
from orchestrator.planning.plan import Plan, Planner, PlanNode
from orchestrator.results.ranking import Candidate, mean_of
from orchestrator.results.stored import headline, replicate_candidates
from orchestrator.store import program_versions
from stereo.errors import StereoError


def scored_protocol(planner: Planner, benchmark) -> str:
    """The protocol a benchmark's results are scored by; `+all-pixels` where its non-occlusion masks are missing
    and the configuration opted in to scoring every GT pixel."""
    return planner.config.protocol + ("+all-pixels" if planner.unmasked(benchmark) else "")


def ranking_basis(planner: Planner, finetunes: dict[str, str], strategy: str = "full",
                  entries: list[dict] = (), failures: list[dict] = (), replicates: dict[str, list[str]] | None = None,
                  noise_ceiling: dict | None = None) -> dict:
    """What a ranking is made from: per benchmark the metric and protocol, per dataset the key of the trained
    node it ranked (the fine-tune, also where `rank --budget halving` stopped it early, so that `mix` can build
    on a halving ranking of the current fine-tunes), the strategy that made it ("full", or the budget strategy)
    and the fraction of its schedule each dataset reached (1 for a full ranking). With seed replicates
    (`replicates: N` >= 2) also `replicates` {dataset: the keys of its replicates 1..N-1} and, where measured, the
    `noise_ceiling` (`orchestrator.stats.noise_ceiling`)."""
    basis = {"benchmarks": {b.benchmark: {"metric": b.metric, "protocol": scored_protocol(planner, b)}
                            for b in planner.config.benchmarks},
             "finetunes": dict(finetunes), "strategy": strategy,
             "fractions": {e["dataset"]: float(e.get("fraction_reached", 1.0)) for e in [*entries, *failures]}}
    if replicates and any(replicates.values()):
        basis["replicates"] = {d: list(keys) for d, keys in replicates.items()}
    if noise_ceiling:
        basis["noise_ceiling"] = noise_ceiling
    return basis


def replicate_keys(replicates: list[tuple[int, dict[str, PlanNode]]]) -> dict[str, list[str]]:
    """{dataset: the keys of its seed replicates 1..N-1} of `Planner.replicates(base)`."""
    out: dict[str, list[str]] = {}
    for _, nodes in replicates:
        for name, node in nodes.items():
            out.setdefault(name, []).append(node.key)
    return out


def ranking_strategy(ranking) -> str | None:
    """"full" or the budget strategy a stored ranking was made by; a ranking stored before the basis named it
    is a halving one where its entries record the fraction they reached."""
    if ranking is None:
        return None
    strategy = (ranking.basis or {}).get("strategy")
    if strategy:
        return strategy
    budgeted = any("fraction_reached" in e for e in [*(ranking.entries or []), *(ranking.failures or [])])
    return "halving" if budgeted else "full"


#: `--ranking` choices: the full ranking when one is current, else a budgeted one ("auto"); or only one kind
RANKING_CHOICES = ("auto", "full", "budget")


def ranked_nodes(entries: list[dict], failures: list[dict]) -> dict[str, str]:
    """{dataset: node key} of what a ranking ranked (or failed to)."""
    return {e["dataset"]: e.get("node") for e in [*entries, *failures]}


def basis_problem(stored: dict | None, wanted: dict) -> str | None:
    """Why a stored ranking's basis is not the current one (None: it is)."""
    if not stored:
        return "the stored ranking does not record what it was made from (made by an older version)"
    problems = []
    for b, now in wanted["benchmarks"].items():
        then = (stored.get("benchmarks") or {}).get(b)
        if then is None:
            problems.append(f"{b} was not ranked")
        elif then != now:
            problems.append(f"{b} was ranked by {then['metric']} ({then['protocol']}), configured now: "
                            f"{now['metric']} ({now['protocol']})")
    then_ft = stored.get("finetunes") or {}
    changed = sorted(d for d in set(then_ft) | set(wanted["finetunes"]) if then_ft.get(d) != wanted["finetunes"].get(d))
    if changed:
        problems.append(f"the fine-tunes of {', '.join(changed)} are not the current configuration's")
    then_rep, now_rep = stored.get("replicates") or {}, wanted.get("replicates") or {}
    if not changed and then_rep != now_rep:
        count = 1 + max((len(v) for v in then_rep.values()), default=0)
        problems.append(f"it was made from {count} seed replicate{'s' if count != 1 else ''} per dataset, "
                        f"configured now: {1 + max((len(v) for v in now_rep.values()), default=0)}")
    return "; ".join(problems) or None


@dataclass
class CurrentResults:
    """The current plan's nodes and what the store holds for them (see the module docstring)."""

    store: Any
    config: ExperimentConfig
    planner: Planner
    plan: Plan
    baseline: PlanNode
    singles: dict[str, PlanNode]
    nodes: dict[str, Any]                                  # stored Node rows of the planned keys
    evaluations: dict[str, Any]                            # evaluation node key -> stored Evaluation (done)
    ranking: Any = None                                    # the stored Ranking that counts (see `choose`)
    ranking_problem: str | None = None                     # why the newest stored ranking does not count
    mix_ranking: Any = None                                # the ranking snapshot the mixes were built from
    mixes: list[PlanNode] = field(default_factory=list)   # MIX_k of mix_ranking that are in the store
    # the other configured models' baselines and mixes (several models: the strategy table's rows)
    other_models: list[tuple[PlanNode, list[PlanNode]]] = field(default_factory=list)
    experiment_id: int | None = None
    keys: set = field(default_factory=set)                 # every key the current configuration plans
    rekeyed: dict = field(default_factory=dict)            # {earlier scheme: stored nodes moved to current keys}
    others: list[Planner] = field(default_factory=list)   # the other configured models' planners
    # seed replicates 1..N-1 of each single run (`replicates: N`; `Planner.replicates`)
    replicates: list[tuple[int, dict[str, PlanNode]]] = field(default_factory=list)
    # {MIX_k key: its seed replicates 1..N-1}, of every model's mixes
    mix_replicates: dict[str, list[PlanNode]] = field(default_factory=dict)
    _earlier: list | None = None

    def earlier(self) -> list[tuple]:
        """The stored results of an earlier plan (`Store.earlier_results`): done evaluations of the experiment (or
        of none) whose keys the current configuration does not plan."""
        if self._earlier is None:
            self._earlier = self.store.earlier_results(self.experiment_id, self.keys)
        return self._earlier

    def earlier_summary(self) -> dict | None:
        """{"results": N, "program_versions": [...], "note": "N results in this store belong to an earlier plan
        (program version X) ..."} of `earlier`, or None when there is none."""
        rows = self.earlier()
        if not rows:
            return None
        versions = program_versions(rows)
        verb = "belongs" if len(rows) == 1 else "belong"
        note = (f"{len(rows)} result{'s' if len(rows) != 1 else ''} in this store {verb} to an earlier plan (program "
                f"version {', '.join(versions)}): the current configuration plans other keys (its computation or "
                f"configuration changed since); `orchestrate export --all` exports them, named so")
        return {"results": len(rows), "program_versions": versions, "note": note}

    def planned(self) -> list[PlanNode]:
        """Every node of the current plan, stored or not: `rank`'s (every model's baseline and evaluations) and
        the mixes `mix` builds for every model from the ranking that counts (none without one). What `config
        show`, `status` and `logs` show."""
        nodes = {n.key: n for n in self.plan}
        for other in self.others:
            nodes.update((n.key, n) for n in other.baseline_plan()[0] if n.key not in nodes)
        order = mix_order(self.ranking, self.config) if self.ranking is not None else []
        for p in [self.planner, *self.others] if order else []:
            try:
                mix_plan, _ = p.mix_plan(order, len(order), self.ranking.id)
            except ConfigError:
                continue
            nodes.update((n.key, n) for n in mix_plan if n.key not in nodes)
        return list(nodes.values())

    @property
    def strategy(self) -> str | None:
        """How the ranking shown was made: "full", or the budget strategy ("halving")."""
        return ranking_strategy(self.ranking)

    @property
    def benchmarks(self) -> list[str]:
        return [b.benchmark for b in self.config.benchmarks]

    def basis(self) -> dict:
        return ranking_basis(self.planner, {name: node.key for name, node in self.singles.items()},
                             replicates=replicate_keys(self.replicates))

    def replicate_nodes(self, dataset: str) -> list[PlanNode]:
        """A training dataset's seed replicates, replicate 0 (the single run) first; [] with one replicate."""
        if not self.replicates:
            return []
        return [self.singles[dataset], *(nodes[dataset] for _, nodes in self.replicates)]

    def replicates_of(self, node: PlanNode) -> list[PlanNode]:
        """A single run's or a mix's seed replicates, replicate 0 (`node`) first; [] with one replicate."""
        if node.key in self.mix_replicates:
            return [node, *self.mix_replicates[node.key]]
        if node.role == "single" and node.datasets and self.singles.get(node.datasets[0]) is node:
            return self.replicate_nodes(node.datasets[0])
        return []

    def model_evaluations(self, model: PlanNode) -> dict[str, Any]:
        """{benchmark: stored Evaluation} of a model node's current evaluations."""
        out = {}
        for ev in self.planner.evaluations(model):
            stored = self.evaluations.get(ev.key)
            if stored is not None:
                out[ev.spec["benchmark"]] = stored
        return out

    def metrics(self, model: PlanNode) -> dict[str, float | None]:
        """{benchmark: headline value by the configured metric} of a model node (None where missing)."""
        evs = self.model_evaluations(model)
        return {b.benchmark: (headline(evs[b.benchmark], b.metric) if b.benchmark in evs else None)
                for b in self.config.benchmarks}

    def candidates(self) -> list[Candidate]:
        """Each training dataset's single run (the mean over its seed replicates where there are several): its
        headline values, or why it has none."""
        return replicate_candidates(self.store, self.config, self.planner, self.baseline, self.singles)

    def model_rows(self) -> list[dict]:
        """Baseline, single runs (with the current ranking's ranks) and mixes, as plain rows:
        {"name", "kind", "datasets", "k", "metrics", "mean", "rank", "node", "state"}."""
        ranks = {(e["dataset"], e.get("node")): e["rank"] for e in (self.ranking.entries if self.ranking else [])}
        rows = [self._row(self.baseline, self.config.pretrain.label, "baseline", None)]
        for ds in self.config.train:
            node = self.singles[ds.name]
            rows.append(self._row(node, ds.name, "single", ranks.get((ds.name, node.key))))
        rows += [self._row(m, m.label, "mix", None) for m in self.mixes]
        for base, mixes in self.other_models:
            rows += [self._row(base, base.label, "baseline", None), *(self._row(m, m.label, "mix", None)
                                                                         for m in mixes)]
        return rows

    def model_nodes(self) -> dict[str, PlanNode]:
        """Every model node of `model_rows`, by key."""
        nodes = [self.baseline, *self.singles.values(), *self.mixes]
        nodes += [n for base, mixes in self.other_models for n in (base, *mixes)]
        return {n.key: n for n in nodes}

    def _row(self, node: PlanNode, name: str, kind: str, rank: int | None) -> dict:
        metrics = self.metrics(node)
        row = self.nodes.get(node.key)
        return {"name": name, "kind": kind, "datasets": list(node.datasets), "k": node.k, "metrics": metrics,
                "mean": mean_of(metrics, self.benchmarks), "rank": rank, "node": node.key,
                "state": row.state if row is not None else "not run"}


def mix_order(ranking, config: ExperimentConfig) -> list[str]:
    """The datasets of a ranking in rank order, up to the first one no longer configured (MIX_k of a ranking
    with a removed dataset lost its meaning from there on)."""
    configured = {d.name for d in config.train}
    order = []
    for entry in sorted(ranking.entries or [], key=lambda e: e["rank"]):
        if entry["dataset"] not in configured:
            break
        order.append(entry["dataset"])
    return order


def _mix_ranking(store, experiment_id: int, current_ranking):
    """The ranking snapshot the experiment's mixes were built from (the latest mix run's), else the current."""
    ids = [link.ranking_id for link in store.links(experiment_id) if link.role == "mix" and link.ranking_id]
    if ids:
        found = store.ranking(experiment_id, ranking_id=max(ids))
        if found is not None:
            return found
    return current_ranking


def choose_ranking(stored: list, basis: dict, choice: str = "auto") -> tuple[Any, str | None]:
    """(the ranking that counts, or None with why) among stored rankings, newest first: those made from the
    current basis; of them a full one, a budgeted one only where no full one exists (`choice` "auto"), or only
    the kind asked for ("full", "budget")."""
    if not stored:
        return None, "no ranking is stored yet"
    matching = [r for r in stored if basis_problem(r.basis, basis) is None]
    full = [r for r in matching if ranking_strategy(r) == "full"]
    budgeted = [r for r in matching if ranking_strategy(r) != "full"]
    found = {"auto": full or budgeted, "full": full, "budget": budgeted}[choice]
    if found:
        return found[0], None
    if matching:   # of the current basis, but not of the kind asked for
        kind = "full" if choice == "full" else "budgeted"
        return None, (f"no {kind} ranking of the current fine-tunes is stored (run `orchestrate rank"
                      f"{' --budget halving' if choice == 'budget' else ''}`)")
    return None, basis_problem(stored[0].basis, basis)


def current_results(store, config: ExperimentConfig, experiment_id: int, *, planner: Planner | None = None,
                    planned=None, ranking: str = "auto") -> CurrentResults:
    """The results of the current configuration's plan (rank plan, and the mixes of the ranking they came from).

    `planned` is a (planner, plan, baseline, singles) tuple already made (`orchestrator.planning.plan.plan_rank`);
    `ranking` one of RANKING_CHOICES (a full ranking counts over a budgeted one unless "budget" is asked)."""
    if planned is None:
        planner = planner or Planner(config)
        plan, base, singles = planner.rank_plan()
    else:
        planner, plan, base, singles = planned
    others = [planner.for_model(m) for m in config.models[1:]]
    other_models = [(p.pretrain(), []) for p in others]
    combined = Plan().extend(plan)
    for b, _ in other_models:
        combined.add(b)
        for e in planner.evaluations(b):
            combined.add(e)
    rekeyed = adopt_earlier(store, config, combined)   # old results whose inputs are proven equal: current keys
    replicates = planner.replicates(base)
    basis = ranking_basis(planner, {name: node.key for name, node in singles.items()},
                          replicates=replicate_keys(replicates))
    # the newest ranking made from the current basis (an older configuration's later ranking does not count),
    # a full one before a budgeted one
    chosen, problem = choose_ranking(store.rankings(experiment_id, source="measured"), basis, ranking)
    mix_ranking = _mix_ranking(store, experiment_id, chosen)
    mixes: list[PlanNode] = []
    mixed = Plan()
    mix_replicates: dict[str, list[PlanNode]] = {}
    if mix_ranking is not None:
        order = mix_order(mix_ranking, config)
        for p, other in [(planner, None), *zip(others, other_models)]:
            if not order:
                break
            try:
                mix_plan, planned_mixes = p.mix_plan(order, len(order), mix_ranking.id)
            except ConfigError:
                continue
            mixed.extend(mix_plan)
            p_base = base if other is None else other[0]
            mix_replicates.update((m.key, p.mix_replicates(m, p_base)) for m in planned_mixes)
            if other is None:
                mixes = planned_mixes
            else:
                other[1].extend(planned_mixes)
    for scheme, moved in adopt_earlier(store, config, mixed).items():
        rekeyed[scheme] = rekeyed.get(scheme, 0) + moved
    combined.extend(mixed)
    keys = set(combined.nodes)
    nodes = {n.key: n for n in store.nodes(keys)}
    mixes = [m for m in mixes if m.key in nodes]
    other_models = [(b, [m for m in ms if m.key in nodes]) for b, ms in other_models]
    model_keys = [base.key, *(n.key for n in singles.values()), *(m.key for m in mixes)]
    model_keys += [n.key for b, ms in other_models for n in (b, *ms)]
    model_keys += [n.key for _, nodes in replicates for n in nodes.values()]
    model_keys += [n.key for m in [*mixes, *(m for _, ms in other_models for m in ms)]
                   for n in mix_replicates.get(m.key, [])]
    evaluations = {e.node_key: e for e in store.evaluations(model_keys=model_keys) if e.node_key in keys}
    return CurrentResults(store=store, config=config, planner=planner, plan=plan, baseline=base, singles=singles, nodes=nodes,
                          evaluations=evaluations, ranking=chosen, ranking_problem=problem,
                          mix_ranking=mix_ranking, mixes=mixes, other_models=other_models, others=others,
                          experiment_id=experiment_id, keys=keys, rekeyed=rekeyed, replicates=replicates,
                          mix_replicates={m.key: mix_replicates.get(m.key, []) for m in
                                          [*mixes, *(m for _, ms in other_models for m in ms)] if mix_replicates.get(m.key)})


def current_results_here(store, config: ExperimentConfig, experiment_id: int, command: str) -> CurrentResults | None:
    """`current_results`, or None with a warning on stderr when the configuration's data cannot be read on this
    machine (a report or export from the store alone then shows every result the experiment links)."""
    try:
        return current_results(store, config, experiment_id)
    except StereoError as exc:
        print(f"orchestrate {command}: warning: cannot plan the configuration here ({exc}); showing every result "
              f"stored for {config.name!r}", file=sys.stderr)
        return None
