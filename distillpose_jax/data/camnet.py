"""CamNet quadruplets from poses and depth: per anchor an easy, a medium and a hard partner (``data.mining``'s
frustum overlaps and rotations, the thresholds adapted to the scene where too few anchors would have a kind).
"""

from __future__ import annotations

import dataclasses

import numpy as np

from distillpose_jax.data import mining
from distillpose_jax.data.pairs import KINDS, Quadruplets
from distillpose_jax.data.sevenscenes import Scene
from distillpose_jax.infra.errors import ConfigError, check_range


@dataclasses.dataclass(frozen=True)
class CamNetConfig:
    candidates: int = 100
    easy_min_overlap: float = 0.4
    easy_max_rotation_deg: float = 30.0
    medium_min_overlap: float = 0.3
    medium_min_rotation_deg: float = 60.0
    hard_min_overlap: float = 0.05
    hard_max_overlap: float = 0.25
    stride: int = 8
    seed: int = 0
    assumed_depth_m: float = 0.0  # only for frames without depth (as NNNetPairConfig.assumed_depth_m; 0: derived)
    # Handheld footage rarely holds pairs that overlap by > 30 % and are rotated by > 60 deg. With ``adapt``,
    # a scene where fewer than ``min_anchor_fraction`` of the anchors have a medium partner gets the medium
    # rotation threshold lowered (never below ``min_medium_rotation_deg``) to the value where that fraction
    # does, and the easy rotation ceiling lowered with it so that easy stays less rotated than medium.
    adapt: bool = True
    min_anchor_fraction: float = 0.5
    min_medium_rotation_deg: float = 10.0

    def check(self) -> None:
        check_range("camnet", self, ints={"candidates": (1, None), "stride": (1, None)},
                    floats={"easy_min_overlap": (0, 1), "easy_max_rotation_deg": (0, 180), "medium_min_overlap": (0, 1),
                            "medium_min_rotation_deg": (0, 180), "hard_min_overlap": (0, 1), "hard_max_overlap": (0, 1),
                            "assumed_depth_m": (0, None), "min_anchor_fraction": (0, 1), "min_medium_rotation_deg": (0, 180)})
        if self.hard_min_overlap > self.hard_max_overlap:
            raise ConfigError(f"camnet.hard_min_overlap ({self.hard_min_overlap}) must not exceed camnet.hard_max_overlap "
                              f"({self.hard_max_overlap})")


def adapted_thresholds(lo: np.ndarray, rot: np.ndarray, cfg: CamNetConfig) -> tuple[float, float]:
    """(medium_min_rotation_deg, easy_max_rotation_deg) for one scene's candidate overlaps / rotations (anchors, candidates).

    Anchor i has a medium partner at threshold r iff m_i > r, m_i its largest rotation among candidates
    overlapping by more than ``medium_min_overlap``; the threshold is the configured one when at least
    ``min_anchor_fraction`` of the anchors pass it, else the (1 - fraction) quantile of m, floored.
    """
    medium, easy = cfg.medium_min_rotation_deg, cfg.easy_max_rotation_deg
    if not cfg.adapt:
        return medium, easy
    m = np.max(np.where(lo > cfg.medium_min_overlap, rot, -np.inf), axis=1)
    if np.mean(m > medium) >= cfg.min_anchor_fraction:
        return medium, easy
    r = float(np.quantile(np.where(np.isfinite(m), m, -1.0), 1.0 - cfg.min_anchor_fraction))  # -1: no candidate
    r = float(np.clip(np.floor(r * 10.0 - 1e-9) / 10.0, cfg.min_medium_rotation_deg, medium))
    return r, min(easy, r)


def adapted_overlaps(lo, hi, rot, cfg: CamNetConfig, medium_rot: float, easy_rot: float) -> dict:
    """The overlap thresholds for one scene, after the rotations: where fewer than ``min_anchor_fraction`` of the
    anchors have an easy (medium) partner, ``easy_min_overlap`` (``medium_min_overlap``) is lowered, not below
    ``hard_max_overlap``; where too few have a hard one (every candidate overlaps a lot: a small capture, or
    views converging on one object), ``hard_max_overlap`` is raised, staying below the easy and medium minima."""
    out = {"easy_min_overlap": cfg.easy_min_overlap, "medium_min_overlap": cfg.medium_min_overlap,
           "hard_max_overlap": cfg.hard_max_overlap}
    if not cfg.adapt:
        return out
    f = cfg.min_anchor_fraction
    best = {key: np.max(np.where(rot_ok, lo, -np.inf), axis=1)
            for key, rot_ok in (("easy_min_overlap", rot < easy_rot), ("medium_min_overlap", rot > medium_rot))}
    for key in best:
        out[key] = mining.relax(best[key], out[key], f, max(cfg.hard_max_overlap, cfg.hard_min_overlap) + 0.01, above=True)
    hard = mining.relax(np.min(np.where(lo > cfg.hard_min_overlap, hi, np.inf), axis=1), cfg.hard_max_overlap, f, 0.9, above=False)
    if hard >= min(out.values()) - 0.01 and hard > cfg.hard_max_overlap:
        # every pair overlaps a lot (views converging on one object): the easy and medium minima move above the
        # hard maximum where their kinds keep their anchors, so that hard stays the least overlapping kind
        for key in best:
            if np.mean(best[key] > hard + 0.01) >= f:
                out[key] = max(out[key], round(hard + 0.01, 2))
        hard = min(hard, min(out["easy_min_overlap"], out["medium_min_overlap"]) - 0.01)
    out["hard_max_overlap"] = max(cfg.hard_max_overlap, round(hard, 2))
    return out


def camnet_report(report: dict) -> list[str]:
    """One line per scene: anchors kept, anchors lacking each kind, and thresholds adapted to the scene."""
    lines = []
    for name, r in report.items():
        line = (f"{name}: {r['total'] - r['anchors']} of {r['total']} anchors have every kind "
                f"(lacking easy {r['easy']}, medium {r['medium']}, hard {r['hard']})")
        if r["adapted"]:
            line += (f"; medium rotation threshold adapted {r['configured_medium_min_rotation_deg']:g} -> "
                     f"{r['medium_min_rotation_deg']:g} deg and easy ceiling -> {r['easy_max_rotation_deg']:g} deg "
                     f"(at {r['configured_medium_min_rotation_deg']:g} deg only {r['medium_at_configured']} anchors had a "
                     "medium partner; camnet.adapt=false keeps the configured values)")
        if r.get("overlaps_adapted"):
            line += f"; overlaps adapted: {', '.join(r['overlaps_adapted'])} (camnet.adapt=false keeps the configured values)"
        lines.append(line)
    return lines


def mine_camnet_quadruplets(scenes: dict[str, Scene], cfg: CamNetConfig = CamNetConfig(), progress: bool = True):
    """CamNet quadruplets; returns (Quadruplets, report): report maps scene -> {'anchors': skipped anchors, 'total',
    kind: anchors lacking it, the effective rotation thresholds and whether they were adapted}. Mined afresh at
    every call: a study mines once and hands the list to its stages (``train.stages.TrainingLists``).

    Per anchor, ``cfg.candidates`` random training frames of the same scene are
    checked; one partner of each kind is drawn at random among the valid ones:
    easy: both overlaps > easy_min_overlap and rotation < easy_max_rotation_deg;
    medium: both > medium_min_overlap and rotation > medium_min_rotation_deg;
    hard: both overlaps in (hard_min_overlap, hard_max_overlap).
    Anchors lacking any kind are skipped and counted, never filled in.
    """
    return _mine_quadruplets(scenes, cfg, progress)


def _mine_quadruplets(scenes: dict[str, Scene], cfg: CamNetConfig, progress: bool):
    rng = np.random.default_rng(cfg.seed)
    out = Quadruplets([], [], {k: [] for k in KINDS}, {k: [] for k in KINDS}, {k: [] for k in KINDS}, {k: [] for k in KINDS})
    skipped: dict[str, dict[str, int]] = {}
    for name, scene in scenes.items():
        depths = mining.training_depths(scene, cfg.stride, cfg.assumed_depth_m, progress)
        cand, th1, th2, rot, _ = mining.candidate_stats(scene, depths, rng, cfg.candidates, cfg.stride, progress)
        lo, hi = np.minimum(th1, th2), np.maximum(th1, th2)
        medium_rot, easy_rot = adapted_thresholds(lo, rot, cfg)
        eff = adapted_overlaps(lo, hi, rot, cfg, medium_rot, easy_rot)
        masks = {
            "easy": (lo > eff["easy_min_overlap"]) & (rot < easy_rot),
            "medium": (lo > eff["medium_min_overlap"]) & (rot > medium_rot),
            "hard": (lo > cfg.hard_min_overlap) & (hi < eff["hard_max_overlap"]),
        }
        at_configured = int(np.sum(np.any((lo > cfg.medium_min_overlap) & (rot > cfg.medium_min_rotation_deg), axis=1)))
        skipped[name] = {"anchors": 0, **{k: 0 for k in KINDS}, "total": len(scene.train),
                         "adapted": medium_rot != cfg.medium_min_rotation_deg or easy_rot != cfg.easy_max_rotation_deg,
                         "medium_min_rotation_deg": medium_rot, "easy_max_rotation_deg": easy_rot,
                         "configured_medium_min_rotation_deg": cfg.medium_min_rotation_deg,
                         "medium_at_configured": at_configured, **eff,
                         "overlaps_adapted": [f"{k} {getattr(cfg, k):g} -> {v:g}" for k, v in eff.items() if v != getattr(cfg, k)]}
        for i, f in enumerate(scene.train):
            choice = {}
            for k in KINDS:
                ok = np.nonzero(masks[k][i])[0]
                if len(ok):
                    choice[k] = rng.choice(ok)
                else:
                    skipped[name][k] += 1
            if len(choice) < len(KINDS):
                skipped[name]["anchors"] += 1
                continue
            out.scenes.append(name)
            out.anchor.append(f.name)
            for k, j in choice.items():
                out.partner[k].append(scene.train[cand[i, j]].name)
                out.theta1[k].append(th1[i, j])
                out.theta2[k].append(th2[i, j])
                out.rotation_deg[k].append(rot[i, j])
    for d in (out.theta1, out.theta2, out.rotation_deg):
        for k in KINDS:
            d[k] = np.asarray(d[k], np.float64)
    return out, skipped
