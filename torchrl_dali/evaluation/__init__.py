"""Zero-shot evaluation, rliable reports, identifiability probes and counterfactuals.

The package exports its entry points; the rest is imported from its module, grouped by job:

- :mod:`~torchrl_dali.evaluation.rollouts`: running policies, :func:`evaluate` / :func:`select_contexts`
  (``zero_shot``: a few contexts), :func:`evaluate_runs` (``grid_evaluation``: runs over a context grid,
  resumable), :func:`load_run` (``runs``: a run directory to a trained agent), ``agent_rollouts`` (a trained
  policy's ĉ, h and tokens along episodes; random-policy episodes);
- :mod:`~torchrl_dali.evaluation.statistics`: ``scores`` (the results table, normalisation, files),
  ``aggregate`` (:func:`iqm_report`, :func:`poi_report`), ``table_files`` (gzip-committed tables);
- :mod:`~torchrl_dali.evaluation.analysis`: :func:`probe_context` / :func:`probe_agent` (``identifiability``),
  ``probe`` (L_FD training on random episodes), :func:`analyse_encoder` (``encoder_instrument``),
  :func:`analyse_counterfactuals` (``agent_counterfactual``, on ``counterfactual``), :func:`write_reports`
  (``reports``), ``plots`` and ``study_report``.

The statistics and plots need the ``eval`` extra (``pip install "torchrl-dali[eval]"``);
they import it lazily, so this package imports without it.
"""

from torchrl_dali.evaluation.analysis.agent_counterfactual import analyse_counterfactuals
from torchrl_dali.evaluation.analysis.encoder_instrument import analyse_encoder
from torchrl_dali.evaluation.analysis.identifiability import probe_agent, probe_context
from torchrl_dali.evaluation.analysis.reports import write_reports
from torchrl_dali.evaluation.rollouts.grid_evaluation import evaluate_runs
from torchrl_dali.evaluation.rollouts.runs import RunLoadError, load_run
from torchrl_dali.evaluation.rollouts.zero_shot import evaluate, select_contexts
from torchrl_dali.evaluation.statistics.aggregate import iqm_report, poi_report

__all__ = [
    "evaluate",
    "select_contexts",
    "evaluate_runs",
    "load_run",
    "RunLoadError",
    "write_reports",
    "iqm_report",
    "poi_report",
    "probe_context",
    "probe_agent",
    "analyse_encoder",
    "analyse_counterfactuals",
]
