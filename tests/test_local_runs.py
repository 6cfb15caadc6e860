"""LocalRuns: follow-up jobs run before the items not started, and a group runs one job at a time."""

import sys

from torchrl_dali.cli.local_runs import Job, LocalRuns

# Appends "<name> start" / "<name> end" to a shared journal around a short sleep.
STEP = """
import sys, time
journal, name = sys.argv[1:3]
with open(journal, "a") as f: f.write(f"{name} start\\n")
time.sleep(0.3)
with open(journal, "a") as f: f.write(f"{name} end\\n")
sys.exit(int(name == "fails"))
"""


def _job(tmp_path, name, group=None):
    return Job(tmp_path / name, [sys.executable, "-c", STEP, str(tmp_path / "journal"), name], group)


def test_followups_run_next_and_one_job_of_a_group_at_a_time(tmp_path):
    # "train" jobs bring an "eval" job each: with one slot it runs before the next training.
    def then(run_dir, code):
        return [_job(tmp_path, f"eval_{run_dir.name}", "eval")] if run_dir.name.startswith("train") else []

    items = [_job(tmp_path, "train_a"), _job(tmp_path, "train_b")]
    result = LocalRuns(items, jobs=1, say=lambda line: None, poll=0.02, then=then).run()
    order = [line.split()[0] for line in (tmp_path / "journal").read_text().splitlines() if line.endswith("start")]
    assert order == ["train_a", "eval_train_a", "train_b", "eval_train_b"]
    assert set(result.codes.values()) == {0} and len(result.codes) == 4
    assert (tmp_path / "eval_train_a" / "stdout.log").is_file()

    # Two slots, three jobs of one group and one without: the group never overlaps itself, the other runs beside.
    (tmp_path / "journal").unlink()
    items = [_job(tmp_path, name, "eval") for name in ("e1", "e2", "fails")] + [_job(tmp_path, "free")]
    result = LocalRuns(items, jobs=2, say=lambda line: None, poll=0.02).run()
    running, overlaps, events = set(), [], (tmp_path / "journal").read_text().splitlines()
    for name, what in (line.split() for line in events):
        if what == "start":
            overlaps.append(sorted(running | {name}))
            running.add(name)
        else:
            running.discard(name)
    assert all(sum(n != "free" for n in names) <= 1 for names in overlaps), overlaps
    assert ["e1", "free"] in overlaps  # the job outside the group took the second slot at once
    assert result.codes[tmp_path / "fails"] == 1 and result.codes[tmp_path / "e2"] == 0
