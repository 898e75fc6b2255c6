"""Credibility audit: re-simulate the best robots of a run under refined settings and check their figures.

A reward found by an optimiser is only worth something if it survives a better-resolved simulation and
comes from a gait a real robot could perform. :func:`audit` takes robots (a morphology with its best
controller), re-simulates each under the reference :class:`~sim.config.SimConfig` and under the
refinements of :func:`sim.credibility.refined_configs`, and flags it by
:func:`sim.credibility.flag_reasons`.

Robots come from three kinds of file (:func:`load_robots`), read as plain JSON (nothing of the service
or the benchmark is imported):

- a ``fabloop bench compare`` run: a directory holding ``rows.jsonl``, ``rows.jsonl.gz`` or
  ``rows/*.jsonl``, or one such file. Each row is one evaluation with ``theta_m``, ``theta_c`` and
  ``reward``;
- a campaign export (``GET /campaigns/{id}/export``, ``"format": "fabloop-campaign"``): every robot of
  every wafer with its trials; parameters are mapped to the simulator's order by the campaign's
  parameter names;
- a JSON list of pairs: ``[[morphology, controller], ...]`` or ``[{"morphology": [...], "controller":
  [...], "reward": ..., "label": ...}, ...]`` (``reward`` and ``label`` optional).

A robot is a distinct morphology; it is represented by its best-reward evaluation. Robots are ranked by
that logged reward (pairs without a reward keep their order, after those with one).
"""

from __future__ import annotations

import gzip
import json
import math
from collections.abc import Callable, Iterable, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from sim.config import SimConfig
from sim.cpg import CONTROLLER_PARAMS, CpgParams
from sim.credibility import (
    FIGURE_NAMES,
    MAX_AIRBORNE_FRACTION,
    MAX_NOSLIP_RATIO,
    MAX_REFINEMENT_LOSS,
    flag_reasons,
    refined_configs,
)
from sim.morphology import MORPHOLOGY_PARAMS, Morphology

EXPORT_FORMAT = "fabloop-campaign"


@dataclass(frozen=True)
class Candidate:
    """A robot to audit.

    Attributes:
        morphology: 3 leg scales, simulator order.
        controller: 8 CPG parameters, simulator order.
        logged_reward: The reward the source recorded (None if it gave none), m.
        label: Where it came from (run and trial, campaign wafer/slot/trial, or list position).
    """

    morphology: tuple[float, ...]
    controller: tuple[float, ...]
    logged_reward: float | None
    label: str


@dataclass
class AuditEntry:
    """The audit of one robot.

    Attributes:
        rank: 1-based rank among the audited robots.
        candidate: The robot.
        results: ``RolloutResult.to_dict()`` under each setting (``"default"``, ``"solver_x2"``,
            ``"dt_half"``).
        change_pct: Reward change of each refinement against the default, % (None when the default
            reward is not positive).
        flags: Reasons the robot is not credible (empty: credible).
    """

    rank: int
    candidate: Candidate
    results: dict[str, dict[str, Any]]
    change_pct: dict[str, float | None]
    flags: list[str] = field(default_factory=list)

    @property
    def flagged(self) -> bool:
        """True if any rule fired."""
        return bool(self.flags)

    def to_dict(self) -> dict[str, Any]:
        """JSON-ready: the robot, rewards and changes per setting, the default episode's figures, flags."""
        default = self.results["default"]
        return {
            "rank": self.rank,
            "label": self.candidate.label,
            "morphology": list(self.candidate.morphology),
            "controller": list(self.candidate.controller),
            "logged_reward": self.candidate.logged_reward,
            "rewards": {name: r["reward"] for name, r in self.results.items()},
            "change_pct": dict(self.change_pct),
            "figures": {name: default[name] for name in FIGURE_NAMES},
            "fell_over": default["fell_over"],
            "results": self.results,
            "flags": list(self.flags),
            "flagged": self.flagged,
        }


def _finite(values: Iterable[Any], n: int, what: str) -> tuple[float, ...]:
    out = tuple(float(v) for v in values)
    if len(out) != n or not all(math.isfinite(v) for v in out):
        raise ValueError(f"{what} must be {n} finite numbers, got {out!r}")
    return out


def _read_json_lines(path: Path) -> list[dict[str, Any]]:
    opener: Callable[..., Any] = gzip.open if path.name.endswith(".gz") else open
    rows = []
    with opener(path, "rt") as fh:
        for line in fh:
            line = line.strip()
            if not line:
                continue
            try:
                rows.append(json.loads(line))
            except json.JSONDecodeError:  # a torn last line of an interrupted run
                break
    return rows


def _rows_files(path: Path) -> list[Path]:
    if path.is_file():
        return [path]
    for name in ("rows.jsonl.gz", "rows.jsonl"):
        if (path / name).is_file():
            return [path / name]
    files = sorted((path / "rows").glob("*.jsonl")) if (path / "rows").is_dir() else []
    if not files:
        raise ValueError(f"{path} holds no rows.jsonl, rows.jsonl.gz or rows/*.jsonl")
    return files


def candidates_from_rows(rows: Iterable[dict[str, Any]]) -> list[Candidate]:
    """One candidate per evaluation row of a ``bench compare`` run."""
    out = []
    for i, row in enumerate(rows):
        label = f"{row.get('run_id', 'row')}#{row.get('experiment_index', i)}"
        out.append(
            Candidate(
                morphology=_finite(row["theta_m"], len(MORPHOLOGY_PARAMS), f"{label}: theta_m"),
                controller=_finite(row["theta_c"], len(CONTROLLER_PARAMS), f"{label}: theta_c"),
                logged_reward=float(row["reward"]),
                label=label,
            )
        )
    return out


def _reorder(values: Sequence[float], names: Sequence[str], wanted: Sequence[str], what: str) -> list[float]:
    if sorted(names) != sorted(wanted):
        raise ValueError(
            f"the simulator needs the {what} parameters {list(wanted)}; the export has {list(names)}"
        )
    by_name = dict(zip(names, values, strict=True))
    return [by_name[n] for n in wanted]


def candidates_from_export(doc: dict[str, Any]) -> list[Candidate]:
    """One candidate per trial of a campaign export document."""
    campaign = doc["campaign"]
    m_names = [p["name"] for p in campaign["morphology_space"]]
    c_names = [p["name"] for p in campaign["controller_space"]]
    m_sim = [p.name for p in MORPHOLOGY_PARAMS]
    c_sim = [p.name for p in CONTROLLER_PARAMS]
    out = []
    for wafer in doc["wafers"]:
        for robot in wafer["robots"]:
            morph = _reorder(robot["morphology"], m_names, m_sim, "morphology")
            for trial in robot["trials"]:
                label = f"wafer {wafer['index']} slot {robot['slot']} trial {trial['index']}"
                out.append(
                    Candidate(
                        morphology=_finite(morph, len(m_sim), f"{label}: morphology"),
                        controller=_finite(
                            _reorder(trial["controller"], c_names, c_sim, "controller"),
                            len(c_sim),
                            f"{label}: controller",
                        ),
                        logged_reward=float(trial["reward"]),
                        label=label,
                    )
                )
    return out


def candidates_from_pairs(items: Sequence[Any]) -> list[Candidate]:
    """One candidate per (morphology, controller) pair of a JSON list."""
    out = []
    for i, item in enumerate(items):
        label = f"pair {i}"
        if isinstance(item, dict):
            morph, ctrl = item["morphology"], item["controller"]
            reward = item.get("reward")
            label = str(item.get("label", label))
        elif isinstance(item, list | tuple) and len(item) == 2:
            morph, ctrl, reward = item[0], item[1], None
        else:
            raise ValueError(f"pair {i}: expected [morphology, controller] or an object, got {item!r}")
        out.append(
            Candidate(
                morphology=_finite(morph, len(MORPHOLOGY_PARAMS), f"{label}: morphology"),
                controller=_finite(ctrl, len(CONTROLLER_PARAMS), f"{label}: controller"),
                logged_reward=None if reward is None else float(reward),
                label=label,
            )
        )
    return out


def load_robots(path: Path) -> tuple[str, list[Candidate]]:
    """Read the candidates of a run directory, a rows file, a campaign export or a list of pairs.

    Returns:
        ``(kind, candidates)``, kind ``"rows"``, ``"export"`` or ``"pairs"``.

    Raises:
        ValueError: The file is none of those, or a value is malformed.
        FileNotFoundError: ``path`` does not exist.
    """
    if not path.exists():
        raise FileNotFoundError(f"{path} does not exist")
    if path.is_dir() or path.name.endswith((".jsonl", ".jsonl.gz")):
        rows = [r for f in _rows_files(path) for r in _read_json_lines(f)]
        return "rows", candidates_from_rows(rows)
    try:
        doc = json.loads(path.read_text())
    except (json.JSONDecodeError, UnicodeDecodeError) as exc:
        raise ValueError(f"{path} is not JSON: {exc}") from None
    if isinstance(doc, dict) and doc.get("format") == EXPORT_FORMAT:
        return "export", candidates_from_export(doc)
    if isinstance(doc, list):
        return "pairs", candidates_from_pairs(doc)
    raise ValueError(f"{path}: expected a campaign export ({EXPORT_FORMAT!r}) or a JSON list of pairs")


def best_distinct(candidates: Sequence[Candidate], top: int) -> list[Candidate]:
    """The ``top`` best robots: one per distinct morphology (its best evaluation), by logged reward.

    Candidates without a logged reward rank after the others, in their order.
    """
    best: dict[tuple[float, ...], tuple[int, Candidate]] = {}
    for i, c in enumerate(candidates):
        held = best.get(c.morphology)
        if held is None:
            best[c.morphology] = (i, c)
        elif c.logged_reward is not None and (
            held[1].logged_reward is None or c.logged_reward > held[1].logged_reward
        ):
            best[c.morphology] = (held[0], c)

    def key(item: tuple[int, Candidate]) -> tuple[int, float, int]:
        i, c = item
        return (0, -c.logged_reward, i) if c.logged_reward is not None else (1, 0.0, i)

    return [c for _, c in sorted(best.values(), key=key)[:top]]


def change_pct(rewards: dict[str, float]) -> dict[str, float | None]:
    """Reward change of each refinement against ``rewards["default"]``, % (None if the default is <= 0)."""
    base = rewards["default"]
    return {
        name: (100.0 * (value - base) / base if base > 0.0 else None)
        for name, value in rewards.items()
        if name != "default"
    }


def audit(
    robots: Sequence[Candidate],
    config: SimConfig | None = None,
    *,
    progress: Callable[[int, int, Candidate], None] | None = None,
) -> list[AuditEntry]:
    """Re-simulate each robot under every setting of :func:`refined_configs` and flag it.

    Args:
        robots: The robots, in rank order.
        config: The reference settings (``SimConfig()`` by default).
        progress: Called with ``(index, total, robot)`` before each robot.

    Returns:
        One :class:`AuditEntry` per robot.
    """
    from sim.rollout import SimEvaluator

    configs = refined_configs(config if config is not None else SimConfig())
    evaluators = {name: SimEvaluator(cfg) for name, cfg in configs.items()}
    entries = []
    try:
        for i, robot in enumerate(robots):
            if progress is not None:
                progress(i, len(robots), robot)
            morph = Morphology.from_sequence(robot.morphology)
            ctrl = CpgParams.from_sequence(robot.controller)
            results = {name: ev.evaluate(morph, ctrl).to_dict() for name, ev in evaluators.items()}
            rewards = {name: float(r["reward"]) for name, r in results.items()}
            entries.append(
                AuditEntry(
                    rank=i + 1,
                    candidate=robot,
                    results=results,
                    change_pct=change_pct(rewards),
                    flags=flag_reasons(rewards, results["default"]),
                )
            )
    finally:
        for ev in evaluators.values():
            ev.close()
    return entries


def settings_summary(config: SimConfig | None = None) -> dict[str, dict[str, Any]]:
    """The audit's settings: for each, its config hash, time step, solver iterations and control steps."""
    out = {}
    for name, cfg in refined_configs(config if config is not None else SimConfig()).items():
        out[name] = {
            "config_hash": cfg.config_hash(),
            "time_step_s": cfg.time_step_s,
            "solver_iterations": cfg.solver_iterations,
            "n_control_steps": cfg.n_control_steps,
        }
    return out


#: The flag rules' thresholds, as reported with an audit.
THRESHOLDS: dict[str, float] = {
    "max_refinement_loss_pct": 100.0 * MAX_REFINEMENT_LOSS,
    "max_airborne_fraction": MAX_AIRBORNE_FRACTION,
    "max_noslip_ratio": MAX_NOSLIP_RATIO,
}
