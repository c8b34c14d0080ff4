"""Whether each number evaluation reports is better high or low: the one table sweeps and reports read."""

from __future__ import annotations

__all__ = ["HIGHER_IS_BETTER", "higher_is_better"]

# every metric key ``uq4r.eval.evaluate`` reports (tests tie this table to the key tuples)
HIGHER_IS_BETTER: dict[str, bool] = {
    # WorldTrack points and scene flow: APD / tau in percent (up), EPE in metres (down)
    "dyn_point_apd": True,
    "dyn_point_epe": False,
    "point_apd": True,
    "point_epe": False,
    "point_epe_unaligned": False,
    "flow_tau": True,
    "flow_epe": False,
    "flow_epe_unaligned": False,
    "flow_tau_t1": True,
    "flow_epe_t1": False,
    # camera pose: AUC fraction (up), trajectory errors (down)
    "auc@5": True,
    "auc@30": True,
    "ate": False,
    "rpe_trans": False,
    "rpe_rot": False,
    # video depth
    "depth_abs_rel": False,
    "depth_delta1": True,
    "depth_pearson": True,
    # alignment-free diagnostics
    "corr_px_median": False,
    "flow_cos_t1": True,
    "flow_epe_t1_unaligned": False,
    "flow_cos_t1_lateral": True,
    "flow_axial_r_t1": True,
}


def higher_is_better(name: str) -> bool:
    """Direction of a reported metric; a per-dataset key ``"<dataset>/<key>"`` takes its key's direction."""
    key = name.rsplit("/", 1)[-1]
    if key not in HIGHER_IS_BETTER:
        raise KeyError(f"metric '{name}' has no declared direction; known metrics: {sorted(HIGHER_IS_BETTER)}")
    return HIGHER_IS_BETTER[key]
