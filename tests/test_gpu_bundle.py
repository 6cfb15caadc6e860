"""benchmarks/gpu_bundle.py without the network: the rebuilt wheel and its RECORD, the size limit on a fake
checkout, the dm_control cuts against what the tasks load, and the README's device command against the limits."""

import csv
import io
import json
import os
import re
import shutil
import subprocess
import sys
import zipfile
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT / "benchmarks"))
import gpu_bundle  # noqa: E402
import gpu_check  # noqa: E402


def _wheel(folder: Path, files: dict[str, bytes], name="demo", version="1.0") -> Path:
    """A small wheel whose RECORD is right (via gpu_bundle's own hash, checked against hashlib below)."""
    path = folder / f"{name}-{version}-py3-none-any.whl"
    info = f"{name}-{version}.dist-info"
    files = dict(files)
    files[f"{info}/METADATA"] = f"Metadata-Version: 2.1\nName: {name}\nVersion: {version}\n".encode()
    files[f"{info}/WHEEL"] = b"Wheel-Version: 1.0\nGenerator: test\nRoot-Is-Purelib: true\nTag: py3-none-any\n"
    rows = [(n, gpu_bundle._record_hash(d), str(len(d))) for n, d in files.items()] + [(f"{info}/RECORD", "", "")]
    text = io.StringIO()
    csv.writer(text, lineterminator="\n").writerows(rows)
    with zipfile.ZipFile(path, "w", compression=zipfile.ZIP_DEFLATED) as z:
        for n, d in files.items():
            z.writestr(n, d)
        z.writestr(f"{info}/RECORD", text.getvalue())
    return path


def test_record_hash_is_the_wheel_formats_urlsafe_sha256_without_padding():
    import base64
    import hashlib

    expected = base64.urlsafe_b64encode(hashlib.sha256(b"abc").digest()).decode().rstrip("=")
    assert gpu_bundle._record_hash(b"abc") == "sha256=" + expected and "=" not in expected


def test_a_rebuilt_wheel_drops_the_cuts_has_a_valid_record_and_pip_installs_it(tmp_path):
    source = _wheel(
        tmp_path,
        {
            "demo/__init__.py": b"VALUE = 1\n",
            "demo/suite/walker.xml": b"<mujoco/>",
            "demo/assets/big.bin": bytes(range(256)) * 40,
            "demo/assets/more/other.bin": b"x" * 500,
        },
    )
    (tmp_path / "out").mkdir()
    target = tmp_path / "out" / source.name
    assert gpu_bundle.rebuild_wheel(source, target, ("demo/assets/",)) == (2, 256 * 40 + 500)
    assert gpu_bundle.check_record(target) == 4  # __init__, walker.xml, METADATA, WHEEL
    with zipfile.ZipFile(target) as z:
        names = set(z.namelist())
        record = z.read("demo-1.0.dist-info/RECORD").decode()
    assert "demo/suite/walker.xml" in names and not any(n.startswith("demo/assets/") for n in names)
    assert "demo/assets" not in record and record.rstrip().endswith("demo-1.0.dist-info/RECORD,,")
    site = tmp_path / "site"
    subprocess.run([sys.executable, *gpu_bundle.PIP_INSTALL, str(site), str(target)], check=True)
    assert (site / "demo" / "__init__.py").read_text() == "VALUE = 1\n"
    assert (site / "demo" / "suite" / "walker.xml").is_file() and not (site / "demo" / "assets").exists()


def test_rebuild_refuses_a_cut_that_matches_nothing_and_writing_over_its_source(tmp_path):
    source = _wheel(tmp_path, {"demo/__init__.py": b""})
    with pytest.raises(ValueError, match=r"cuts \['demo/locomotion/'\] match no file"):
        gpu_bundle.rebuild_wheel(source, tmp_path / "slim.whl", ("demo/locomotion/",))
    assert not (tmp_path / "slim.whl").exists()
    with pytest.raises(ValueError, match="target must differ from source"):
        gpu_bundle.rebuild_wheel(source, source, ())


def _tamper(wheel: Path, out: Path, edit) -> Path:
    """Copies ``wheel`` to ``out`` with ``edit(name, data) -> data or None`` applied to each entry."""
    with zipfile.ZipFile(wheel) as zin, zipfile.ZipFile(out, "w") as zout:
        for info in zin.infolist():
            data = edit(info.filename, zin.read(info))
            if data is not None:
                zout.writestr(info.filename, data)
    return out


@pytest.mark.parametrize(
    "edit, message",
    [
        (lambda n, d: b"VALUE = 2\n" if n == "demo/__init__.py" else d, "demo/__init__.py does not match"),
        (lambda n, d: None if n == "demo/data.txt" else d, r"RECORD rows without a file \['demo/data.txt'\]"),
        (
            lambda n, d: d.replace(b"demo/data.txt,", b"demo/renamed.txt,") if n.endswith("RECORD") else d,
            r"files not in RECORD \['demo/data.txt'\]",
        ),
        (
            lambda n, d: d + b"demo/__init__.py,sha256=x,1\n" if n.endswith("RECORD") else d,
            "lists demo/__init__.py twice",
        ),
    ],
    ids=["changed file", "file gone", "file not listed", "duplicate row"],
)
def test_check_record_names_what_is_wrong(tmp_path, edit, message):
    good = _wheel(tmp_path, {"demo/__init__.py": b"VALUE = 1\n", "demo/data.txt": b"data"})
    assert gpu_bundle.check_record(good) == 4
    with pytest.raises(ValueError, match=message):
        gpu_bundle.check_record(_tamper(good, tmp_path / "bad.whl", edit))


def _git(cwd, *args):
    subprocess.run(["git", *args], cwd=cwd, check=True, capture_output=True)


@pytest.mark.skipif(shutil.which("git") is None, reason="needs git")
def test_the_size_limit_counts_tracked_untracked_and_carried_files_not_ignored_ones(tmp_path, capsys):
    repo = tmp_path / "repo"
    repo.mkdir()
    _git(repo, "init", "-q")
    (repo / ".gitignore").write_text("/.whl/\nbuild/\n")
    (repo / "tracked.bin").write_bytes(b"t" * 3 * gpu_bundle.MIB)
    _git(repo, "add", ".gitignore", "tracked.bin")
    (repo / "untracked.txt").write_bytes(b"u" * 1000)
    (repo / "build").mkdir()
    (repo / "build" / "cache.whl").write_bytes(b"c" * 5 * gpu_bundle.MIB)  # ignored, not carried: not counted
    (repo / ".whl").mkdir()
    (repo / ".whl" / "a.whl").write_bytes(b"w" * 2 * gpu_bundle.MIB)
    sizes = gpu_bundle.travelling_sizes(repo, [repo / ".whl"])
    assert sizes == {
        "tracked files": 3 * gpu_bundle.MIB + len("/.whl/\nbuild/\n"),
        "untracked, not ignored": 1000,
        ".whl/ (carried)": 2 * gpu_bundle.MIB,
    }
    common = ["--sizes-only", "--no-gl", "--root", str(repo)]
    assert gpu_bundle.main([*common, "--limit-mib", "5.1"]) == 0
    assert gpu_bundle.main([*common, "--limit-mib", "4.9"]) == 1
    out = capsys.readouterr().out
    assert "total: 5.00 MiB, limit 5.1 MiB: ok" in out and "total: 5.00 MiB, limit 4.9 MiB: OVER by 0.10 MiB" in out
    with pytest.raises(RuntimeError, match="is not a git checkout"):
        gpu_bundle.travelling_sizes(tmp_path / "repo" / "build", [])


def test_find_wheel_matches_the_name_as_pip_saves_it_and_wants_exactly_one(tmp_path):
    (tmp_path / "dm_control-1.0.54-py3-none-any.whl").write_bytes(b"")
    (tmp_path / "mujoco_core-4.2.0-cp312-cp312-manylinux_2_28_x86_64.whl").write_bytes(b"")
    assert gpu_bundle.find_wheel(tmp_path, "dm-control==1.0.54").name.startswith("dm_control-1.0.54")
    assert gpu_bundle.find_wheel(tmp_path, "mujoco-core==4.2.0").name.startswith("mujoco_core-4.2.0")
    with pytest.raises(FileNotFoundError, match=r"expected one wheel of mujoco==4.2.0"):
        gpu_bundle.find_wheel(tmp_path, "mujoco==4.2.0")


_LOADS = """
import json, sys
import dm_control.utils.io as resources
read = []
original = resources.GetResource
resources.GetResource = lambda name, mode="rb": (read.append(name), original(name, mode))[1]
from torchrl_dali.envs import TASKS, make_env
for task in TASKS:
    env = make_env(task, seed=0)
    env.rollout(3)
import dm_control
root = dm_control.__path__[0].rsplit("dm_control", 1)[0]
files = [getattr(m, "__file__", None) or "" for m in list(sys.modules.values())]
files = [f for f in files if f.startswith(root + "dm_control")]
print(json.dumps({"read": read, "modules": files, "root": root, "tasks": list(TASKS),
                  "imported": sorted(n for n in ("labmaze", "mujoco.studio", "gymnasium") if n in sys.modules)}))
"""


def test_the_dm_control_cuts_hold_nothing_the_tasks_import_or_read():
    """Every module the tasks import from dm_control, and every file they read through its resource loader, lies
    outside the cuts; nor do they import the packages the bundle leaves out (the --check on the bundle itself
    proves the same by running without them)."""
    env = dict(os.environ, PYTHONPATH=str(ROOT), MUJOCO_GL="egl")
    result = subprocess.run([sys.executable, "-c", _LOADS], capture_output=True, text=True, env=env, timeout=300)
    assert result.returncode == 0, result.stderr[-2000:]
    report = json.loads(result.stdout.strip().splitlines()[-1])
    assert report["tasks"] == ["ball_in_cup-catch", "walker-walk", "quadruped-walk"]
    relative = [str(Path(p).resolve().relative_to(Path(report["root"]).resolve())) for p in report["read"]]
    relative += [str(Path(p).relative_to(report["root"])) for p in report["modules"]]
    assert any(p.startswith("dm_control/suite/walker.xml") for p in relative)  # the loader was seen
    assert any(p.startswith("dm_control/suite/common/") for p in relative)
    assert [p for p in relative if p.startswith(gpu_bundle.DM_CONTROL_CUTS)] == []
    assert report["imported"] == []


def _device_command() -> str:
    section = (ROOT / "benchmarks" / "README.md").read_text().split("## The GPU check on the device machine", 1)[1]
    blocks = re.findall(r"```bash\n(.*?)```", section.split("\n## ", 1)[0], flags=re.S)
    assert len(blocks) == 1, blocks
    return blocks[0].strip()


def test_the_readme_device_command_fits_the_device_limits():
    command = _device_command()
    assert "\n" not in command and len(command) <= 2000  # one `run` command: 2,000 characters at most
    assert "python3 " + " ".join(gpu_bundle.PIP_INSTALL) + " /tmp/site .whl/*.whl" in command  # as --check installs
    assert "export PYTHONPATH=/tmp/site" in command and "for f in .gl/*.deb" in command
    call = command.rsplit(";", 1)[1].strip()
    assert call == 'python3 benchmarks/gpu_check.py --out "$OUT"'  # the default budget, so the numbers below hold
    section = (ROOT / "benchmarks" / "README.md").read_text().split("## The GPU check on the device machine", 1)[1]
    carried = re.search(r"`carry: \[(.*?)\]` and `timeout_s: (\d+)`", section)
    assert carried and [c.strip().strip('"') for c in carried.group(1).split(",")] == [".whl", ".gl"]
    timeout = int(carried.group(2))
    # 6 minutes a call (a second call must fit in the 15 minutes), with the install's seconds beside the budget
    assert sum(gpu_check.GPU_BOXES.values()) <= gpu_check.GPU_BUDGET <= timeout - 20 and timeout <= 360
    # what comes back: at most 8 files, straight under $OUT (tee's install.log and gpu_check's three)
    written = {"install.log", "gpu_check.md", "gpu_check.json", "gpu_check.log"}
    assert len(written) <= 8 and all(name in section for name in written)
    gitignore = (ROOT / ".gitignore").read_text().splitlines()
    assert "/.whl/" in gitignore and "/.gl/" in gitignore  # carried, never tracked: they travel once, by carry


def test_a_second_call_for_the_compiled_part_fits_the_same_budget():
    second = re.search(r"--parts (\S+) --box compiled=(\d+)", (ROOT / "benchmarks" / "README.md").read_text())
    assert second and second.group(1) == "env,compiled"
    assert gpu_check.GPU_BOXES["env"] + int(second.group(2)) <= gpu_check.GPU_BUDGET


def test_the_torch_range_includes_the_gpu_machines_torch_and_this_one():
    tomllib = pytest.importorskip("tomllib")
    import torch
    from packaging.requirements import Requirement

    dependencies = tomllib.loads((ROOT / "pyproject.toml").read_text())["project"]["dependencies"]
    (spec,) = [Requirement(d).specifier for d in dependencies if Requirement(d).name == "torch"]
    assert spec.contains("2.11.0") and not spec.contains("2.10.0")  # the GPU machine's; torchrl 0.15 needs 2.11
    assert spec.contains(torch.__version__.split("+")[0])
