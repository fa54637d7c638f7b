"""Evaluation statistics (Appendix D.2, Appendix E): suite aggregation, seed summaries, exact sign
tests, block and episode bootstraps, correlations, the blind real-robot protocol, and held-out
representation readouts. The public API is re-exported here.

The readouts need torch (the shared ridge); they load on first use so that the protocol commands,
which an evaluator may run on a laptop, start without importing torch.
"""

import importlib

from predroute.stats.aggregate import PERTURBATIONS, UNPERTURBED, aggregate_suites, seed_summary
from predroute.stats.bootstrap import Interval, block_bootstrap_ci, bootstrap_ci
from predroute.stats.protocol import Block, read_blocks, write_sheets
from predroute.stats.scoring import (
    pairwise_sign_tests,
    read_key,
    read_trials,
    stage_counts,
    success_table,
)
from predroute.stats.significance import Correlation, pearson_r, sign_test

_READOUTS = (
    "CVPredictions", "compare_streams", "episode_folds", "future_pairs", "grouped_cv_predictions",
    "readout_gap", "readout_interval", "readout_score", "seconds_to_steps",
)

__all__ = [
    "PERTURBATIONS", "UNPERTURBED", "aggregate_suites", "seed_summary",
    "Interval", "block_bootstrap_ci", "bootstrap_ci",
    "Correlation", "pearson_r", "sign_test",
    "Block", "read_blocks", "write_sheets",
    "read_key", "read_trials", "success_table", "pairwise_sign_tests", "stage_counts",
    *_READOUTS,
]


def __getattr__(name: str):
    if name in _READOUTS:
        return getattr(importlib.import_module("predroute.stats.readouts"), name)
    raise AttributeError(f"module 'predroute.stats' has no attribute {name!r}")
