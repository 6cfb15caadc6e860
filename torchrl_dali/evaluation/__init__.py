"""Zero-shot evaluation, rliable reports, identifiability probes and counterfactuals.

The statistics and plots need the ``eval`` extra (``pip install "torchrl-dali[eval]"``);
they import it lazily, so this package imports without it.
"""

from torchrl_dali.evaluation.agent_counterfactual import analyse_counterfactuals, counterfactual_starts
from torchrl_dali.evaluation.agent_probe import plot_agent_probe, probe_agent
from torchrl_dali.evaluation.agent_rollouts import AgentRollouts, collect_agent_rollouts
from torchrl_dali.evaluation.aggregate import iqm_report, poi_report
from torchrl_dali.evaluation.counterfactual import CounterfactualProtocol, rank_dimensions, world_model_imagination
from torchrl_dali.evaluation.encoder_instrument import EncoderDataSpec, analyse_encoder, encoder_dataset
from torchrl_dali.evaluation.grid_evaluation import EvaluationResult, evaluate_runs, load_contexts
from torchrl_dali.evaluation.identifiability import plot_probe, probe_context
from torchrl_dali.evaluation.plots import plot_heatmaps, plot_iqm, plot_learning_curves, plot_poi
from torchrl_dali.evaluation.probe import r2_score, ridge_probe
from torchrl_dali.evaluation.reports import report_from_file, write_reports
from torchrl_dali.evaluation.runs import LoadedRun, RunLoadError, load_run, weights_digest
from torchrl_dali.evaluation.scores import (
    ResultsLog,
    episode_rows,
    normalize_scores,
    read_results,
    result_row,
    results_table,
    write_results,
)
from torchrl_dali.evaluation.zero_shot import evaluate, select_contexts

__all__ = [
    "AgentRollouts",
    "CounterfactualProtocol",
    "EncoderDataSpec",
    "EvaluationResult",
    "LoadedRun",
    "RunLoadError",
    "analyse_counterfactuals",
    "analyse_encoder",
    "collect_agent_rollouts",
    "counterfactual_starts",
    "encoder_dataset",
    "evaluate_runs",
    "load_contexts",
    "load_run",
    "weights_digest",
    "plot_agent_probe",
    "probe_agent",
    "report_from_file",
    "write_reports",
    "ResultsLog",
    "episode_rows",
    "evaluate",
    "iqm_report",
    "normalize_scores",
    "plot_heatmaps",
    "plot_iqm",
    "plot_learning_curves",
    "plot_poi",
    "plot_probe",
    "poi_report",
    "probe_context",
    "r2_score",
    "rank_dimensions",
    "read_results",
    "result_row",
    "results_table",
    "ridge_probe",
    "select_contexts",
    "world_model_imagination",
    "write_results",
]
