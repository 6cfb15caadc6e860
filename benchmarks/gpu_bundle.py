"""The wheels benchmarks/gpu_check.py needs on the GPU machine, slimmed to fit what one call may carry, and checked.

The GPU machine has Python 3.12 and torch 2.11 but no torchrl, tensordict, dm_control or MuJoCo, and fetches
nothing; everything one call sends (the repository's tracked and untracked-not-ignored files, and the carried
folders) must stay under 64 MiB. Run from the repository root::

    python benchmarks/gpu_bundle.py                         # download, slim, print the total; exit 1 above 60 MiB
    python benchmarks/gpu_bundle.py --check PYTHON3.12      # ... then install from the bundle alone into a fresh
                                                            #     folder for PYTHON and step every task

It writes two git-ignored folders that the device command carries (benchmarks/README.md, "The GPU check on the
device machine"):

- ``.whl/``: the wheels of :data:`WHEELS` for CPython 3.12 on manylinux x86-64 (``pip download --no-deps
  --only-binary=:all:``, cached under ``build/gpu_bundle/``), dm_control rebuilt without what
  ``dm_control.suite`` never loads (:data:`DM_CONTROL_CUTS`: the locomotion and manipulation assets, the dog's
  meshes, test assets), a valid wheel with a new RECORD;
- ``.gl/``: the EGL / OpenGL loader libraries as Debian packages (``apt-get download``), unpacked there only
  when the machine has no ``libEGL.so.1``; ``--no-gl`` leaves them out.

Left out on purpose (:data:`LEFT_OUT`): mujoco-studio and mujoco-studio-wasm (MuJoCo's GUI and its web build:
``import mujoco`` and rendering run without them), labmaze (only dm_control.locomotion's mazes use it),
gymnasium and rliable (not imported by the check). ``--check`` proves each cut: it installs the bundle with the
device command's own pip line into an empty folder, then, in ``PYTHON`` with only that folder and the repository
on its path, imports the packages (each must come from the bundle), and builds, resets and steps every task of
``torchrl_dali.envs.TASKS``, featurized and pixels (EGL), asserting shapes and finite values.
"""

from __future__ import annotations

import argparse
import base64
import csv
import hashlib
import io
import os
import shutil
import subprocess
import sys
import tempfile
import time
import zipfile
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
MIB = 2**20
#: The goal (issue 28): the device machine refuses a call above 64 MiB; keep 4 MiB of room.
LIMIT_MIB = 60.0
#: What the device lacks, pinned (the versions the development venv tests). Its image already has numpy,
#: scipy, absl-py, lxml, pyparsing, protobuf, setuptools, requests, tqdm, attrs, wrapt, cloudpickle, packaging,
#: typing-extensions, pandas, scikit-learn, matplotlib, pytest, pytest-xdist and pytest-timeout
#: (the device docs, "Python packages already there").
WHEELS = (
    "torchrl==0.15.0",
    "tensordict==0.15.7",
    "pyvers==0.2.3",  # tensordict, torchrl
    "hoptorch==0.1.4",  # torchrl
    "dm-control==1.0.54",
    "dm-env==2.0",  # dm_control.rl
    "dm-tree==0.1.10",  # dm_control
    "mujoco==4.2.0",  # since 4.2 only `mujoco/__init__.py`; the bindings are mujoco-core's
    "mujoco-core==4.2.0",
    "pyopengl==4.0.0",  # dm_control's and MuJoCo's EGL contexts
    "glfw==2.11.1",  # imported by mujoco's and dm_control's rendering modules
)
#: Dependencies of the above that the bundle leaves out, and why.
LEFT_OUT = {
    "mujoco-studio": "MuJoCo's GUI (mujoco/studio, Filament); import mujoco and EGL rendering run without it",
    "mujoco-studio-wasm": "the web build of that GUI",
    "websockets": "mujoco-studio's",
    "labmaze": "only dm_control.locomotion's maze arenas import it",
    "gymnasium": "not imported by torchrl_dali or by torchrl's dm_control wrapper",
    "rliable": "only the evaluation aggregates (tests/test_aggregate.py skips without it)",
}
#: Paths inside the dm_control wheel that the rebuilt wheel leaves out: nothing under dm_control.suite imports or
#: reads them (the dog's meshes are read only by suite.load("dog", ...), which torchrl_dali never asks for).
DM_CONTROL_CUTS = (
    "dm_control/locomotion/",
    "dm_control/manipulation/",
    "dm_control/suite/dog_assets/",
    "dm_control/mujoco/testing/",
    "dm_control/mjcf/test_assets/",
    "dm_control/third_party/kinova/",
    "dm_control/blender/",
)
#: The EGL / OpenGL loaders (glvnd), as the device docs' recipe downloads them (without Vulkan's).
GL_PACKAGES = ("libegl1", "libglvnd0", "libopengl0", "libgl1", "libglx0", "libgles2")
#: pip's tags for the device: CPython 3.12 on manylinux x86-64 (pip matches each glibc version exactly).
PLATFORMS = [f"manylinux_2_{n}_x86_64" for n in (17, 24, 27, 28, 31, 34, 35)] + [
    "manylinux2014_x86_64",
    "manylinux1_x86_64",
]
#: The install line of the device command (benchmarks/README.md), also used by --check.
PIP_INSTALL = ["-m", "pip", "install", "-q", "--no-index", "--no-deps", "--no-compile", "--no-cache-dir"]
PIP_INSTALL += ["--upgrade", "--target"]


# ------------------------------------------------------------------------------------------- wheels
def _record_hash(data: bytes) -> str:
    digest = base64.urlsafe_b64encode(hashlib.sha256(data).digest()).rstrip(b"=").decode()
    return f"sha256={digest}"


def _record_path(names) -> str:
    records = [n for n in names if n.count("/") == 1 and n.endswith(".dist-info/RECORD")]
    if len(records) != 1:
        raise ValueError(f"a wheel has exactly one <name>.dist-info/RECORD, found {records}")
    return records[0]


def rebuild_wheel(source: Path, target: Path, cuts: tuple[str, ...]) -> tuple[int, int]:
    """Writes ``source`` again as ``target`` without the files under the path prefixes ``cuts``.

    The RECORD lists every kept file with its sha256 and size, and itself without a hash, as the wheel format
    asks; signatures of the old RECORD (``RECORD.jws``, ``RECORD.p7s``) are dropped. Entries keep their order,
    dates and permissions.

    Args:
        source: the wheel to slim.
        target: where to write the slimmed wheel (not ``source``).
        cuts: path prefixes inside the wheel, e.g. ``("pkg/assets/",)``; a prefix that matches nothing is an
            error, since it means the wheel is not the one the cut was written for.

    Returns:
        ``(files dropped, bytes dropped uncompressed)``.

    Examples:
        >>> import tempfile, zipfile
        >>> folder = Path(tempfile.mkdtemp())
        >>> with zipfile.ZipFile(folder / "demo-1.0-py3-none-any.whl", "w") as z:
        ...     z.writestr("demo/__init__.py", "x = 1\\n")
        ...     z.writestr("demo/big/data.bin", b"0" * 1000)
        ...     z.writestr("demo-1.0.dist-info/RECORD", "")
        >>> rebuild_wheel(folder / "demo-1.0-py3-none-any.whl", folder / "slim.whl", ("demo/big/",))
        (1, 1000)
        >>> check_record(folder / "slim.whl")  # demo/__init__.py
        1
    """
    if Path(source).resolve() == Path(target).resolve():
        raise ValueError(f"target must differ from source, got {target}")
    dropped, dropped_bytes, used = 0, 0, set()
    rows = []
    with zipfile.ZipFile(source) as zin:
        infos = zin.infolist()
        record = _record_path([i.filename for i in infos])
        with zipfile.ZipFile(target, "w", compression=zipfile.ZIP_DEFLATED) as zout:
            for info in infos:
                name = info.filename
                hit = next((c for c in cuts if name.startswith(c)), None)
                if hit is not None:
                    used.add(hit)
                    dropped += 1
                    dropped_bytes += info.file_size
                    continue
                if name == record or name in (record + ".jws", record + ".p7s"):
                    continue
                data = zin.read(info)
                zout.writestr(info, data, compress_type=zipfile.ZIP_DEFLATED)
                if not name.endswith("/"):
                    rows.append((name, _record_hash(data), str(len(data))))
            rows.append((record, "", ""))
            text = io.StringIO()
            csv.writer(text, lineterminator="\n").writerows(rows)
            zout.writestr(zipfile.ZipInfo(record, date_time=infos[-1].date_time), text.getvalue())
    unused = [c for c in cuts if c not in used]
    if unused:
        Path(target).unlink()
        raise ValueError(f"cuts {unused} match no file of {Path(source).name}: is it the wheel they were written for?")
    return dropped, dropped_bytes


def check_record(wheel: Path) -> int:
    """Checks that a wheel's RECORD lists each of its files once, with the right sha256 and size, and nothing else.

    Args:
        wheel: the ``.whl`` file.

    Returns:
        The number of files RECORD vouches for (itself not counted).

    Raises:
        ValueError: a file missing from RECORD or RECORD naming a missing file, a wrong hash or size, a RECORD
            row for a file other than itself without a hash, or a duplicate row (each named).
    """
    with zipfile.ZipFile(wheel) as z:
        names = [i.filename for i in z.infolist() if not i.filename.endswith("/")]
        record = _record_path(names)
        rows = list(csv.reader(io.StringIO(z.read(record).decode())))
        listed: dict[str, tuple[str, str]] = {}
        for row in rows:
            if not row:
                continue
            if len(row) != 3:
                raise ValueError(f"{Path(wheel).name}: RECORD row {row} does not have 3 fields")
            path, digest, size = row
            if path in listed:
                raise ValueError(f"{Path(wheel).name}: RECORD lists {path} twice")
            listed[path] = (digest, size)
        signatures = {record + ".jws", record + ".p7s"}
        missing = sorted(set(names) - set(listed) - signatures)
        extra = sorted(set(listed) - set(names))
        if missing or extra:
            raise ValueError(
                f"{Path(wheel).name}: files not in RECORD {missing[:5]}, RECORD rows without a file {extra[:5]}"
            )
        for path, (digest, size) in listed.items():
            if path == record:
                continue
            if not digest:
                raise ValueError(f"{Path(wheel).name}: RECORD has no hash for {path}")
            data = z.read(path)
            if digest != _record_hash(data) or size != str(len(data)):
                raise ValueError(f"{Path(wheel).name}: {path} does not match its RECORD row (hash or size)")
    return len(listed) - 1


def download(requirements, cache: Path, python: str) -> list[Path]:
    """``pip download`` of each requirement alone (``--no-deps``) for CPython 3.12 manylinux x86-64."""
    cache.mkdir(parents=True, exist_ok=True)
    command = [python, "-m", "pip", "download", "-q", "--no-deps", "--only-binary=:all:", "--python-version", "3.12"]
    command += ["--implementation", "cp"]
    for platform in PLATFORMS:
        command += ["--platform", platform]
    command += ["-d", str(cache), *requirements]
    subprocess.run(command, check=True)
    return [find_wheel(cache, requirement) for requirement in requirements]


def _normalise(name: str) -> str:
    return name.lower().replace("-", "_").replace(".", "_")


def find_wheel(folder: Path, requirement: str) -> Path:
    """The one wheel of ``name==version`` in ``folder`` (file names spell the name with underscores)."""
    name, _, version = requirement.partition("==")
    hits = [
        p
        for p in Path(folder).glob("*.whl")
        if _normalise(p.name.split("-")[0]) == _normalise(name) and p.name.split("-")[1] == version
    ]
    if len(hits) != 1:
        raise FileNotFoundError(f"expected one wheel of {requirement} in {folder}, found {[p.name for p in hits]}")
    return hits[0]


def build_wheels(cache: Path, out: Path, python: str) -> list[dict]:
    """Downloads :data:`WHEELS` into ``cache`` and writes the bundle into ``out`` (old wheels there removed)."""
    sources = download(WHEELS, cache, python)
    out.mkdir(exist_ok=True)
    for old in out.glob("*.whl"):  # two versions of one package would stop the device's install
        old.unlink()
    rows = []
    for requirement, source in zip(WHEELS, sources, strict=True):
        target = out / source.name
        if requirement.startswith("dm-control=="):
            files, dropped = rebuild_wheel(source, target, DM_CONTROL_CUTS)
            note = f"rebuilt without {files} files ({dropped / MIB:.1f} MiB unpacked): " + ", ".join(DM_CONTROL_CUTS)
        else:
            shutil.copy2(source, target)
            note = ""
        files = check_record(target)
        rows.append(
            {
                "wheel": target.name,
                "downloaded": source.stat().st_size,
                "bundled": target.stat().st_size,
                "files": files,
                "note": note,
            }
        )
    return rows


def download_gl(out: Path) -> list[Path]:
    """The device docs' recipe: the loader packages for amd64 through apt, with their lists apart."""
    if shutil.which("apt-get") is None:
        raise RuntimeError("apt-get is not on this machine: run with --no-gl, or bring .gl/ from a Debian machine")
    out.mkdir(exist_ok=True)
    for old in out.glob("*.deb"):
        old.unlink()
    lists = Path(tempfile.gettempdir()) / "gpu_bundle_apt_lists"
    (lists / "partial").mkdir(parents=True, exist_ok=True)
    options = ["-oAPT::Architecture=amd64", "-oAPT::Architectures=amd64", f"-oDir::State::Lists={lists}"]
    options.append("-oAPT::Sandbox::User=root")  # (root downloading into a folder the _apt user cannot write)
    subprocess.run(["apt-get", "-qq", *options, "update"], check=True, stdout=subprocess.DEVNULL)
    subprocess.run(["apt-get", "-qq", *options, "download", *GL_PACKAGES], check=True, cwd=out)
    debs = sorted(out.glob("*.deb"))
    if len(debs) != len(GL_PACKAGES):
        raise RuntimeError(f"expected {len(GL_PACKAGES)} packages in {out}, found {[p.name for p in debs]}")
    return debs


# ------------------------------------------------------------------------------------------- sizes
def _git_files(root: Path, *args: str) -> list[Path]:
    result = subprocess.run(["git", "ls-files", "-z", *args], cwd=root, capture_output=True, check=True)
    return [root / name for name in result.stdout.decode().split("\0") if name]


def folder_bytes(folder: Path) -> int:
    """Bytes of the plain files under ``folder`` (0 if it does not exist); links are not followed."""
    folder = Path(folder)
    if not folder.is_dir():
        return 0
    return sum(p.lstat().st_size for p in folder.rglob("*") if p.is_file() and not p.is_symlink())


def travelling_sizes(root: Path, carried: list[Path]) -> dict[str, int]:
    """Bytes that one device call sends: the tracked files, the untracked ones git does not ignore, and each
    carried folder (the carry limit counts them all together).

    Raises:
        RuntimeError: ``root`` is not a git checkout (the device call sends what git tracks, so it must be one).
    """
    if not (Path(root) / ".git").exists():
        raise RuntimeError(f"{root} is not a git checkout: the device call sends a checkout's files")
    carried = [Path(folder).resolve() for folder in carried]
    sizes = {}
    for label, args in (
        ("tracked files", ("--cached",)),
        ("untracked, not ignored", ("--others", "--exclude-standard")),
    ):
        files = [p for p in _git_files(Path(root), *args) if p.is_file() or p.is_symlink()]
        files = [p for p in files if not any(folder in p.resolve().parents for folder in carried)]  # counted below
        sizes[label] = sum(p.lstat().st_size for p in files)
    for folder in carried:
        sizes[f"{Path(folder).name}/ (carried)"] = folder_bytes(folder)
    return sizes


def size_report(sizes: dict[str, int], limit_mib: float) -> tuple[str, bool]:
    """The table of what travels and whether the total is within ``limit_mib``.

    Examples:
        >>> text, ok = size_report({"tracked files": 30 * MIB, ".whl/ (carried)": 31 * MIB}, 60.0)
        >>> ok, text.splitlines()[-1]
        (False, 'total: 61.00 MiB, limit 60.0 MiB: OVER by 1.00 MiB')
    """
    lines = [f"{label:>28}: {size / MIB:7.2f} MiB" for label, size in sizes.items()]
    total = sum(sizes.values()) / MIB
    ok = total <= limit_mib
    verdict = "ok" if ok else f"OVER by {total - limit_mib:.2f} MiB"
    lines.append(f"total: {total:.2f} MiB, limit {limit_mib} MiB: {verdict}")
    return "\n".join(lines), ok


# ------------------------------------------------------------------------------------------- check
def install_bundle(python: str, wheels: Path, site: Path) -> float:
    """Installs every wheel of ``wheels`` into ``site`` with the device command's pip line; returns seconds."""
    start = time.perf_counter()
    files = sorted(str(p) for p in Path(wheels).glob("*.whl"))
    subprocess.run([python, *PIP_INSTALL, str(site), *files], check=True)
    return time.perf_counter() - start


def step_tasks(site: Path, steps: int = 5) -> list[str]:
    """In this process (whose path holds ``site`` and the repository): every bundled package comes from
    ``site``, and every task of ``TASKS`` builds, resets and steps, featurized and pixels."""
    os.environ.setdefault("MUJOCO_GL", "egl")
    import torch

    site = Path(site).resolve()
    lines = []
    bundled = (
        "torchrl",
        "tensordict",
        "dm_control",
        "dm_env",
        "tree",
        "mujoco",
        "OpenGL",
        "glfw",
        "pyvers",
        "hoptorch",
    )
    for module in bundled:
        imported = __import__(module)
        origin = Path(imported.__file__).resolve()
        if site not in origin.parents:
            raise RuntimeError(f"{module} came from {origin}, not from the bundle's {site}")
    from dm_control import _render

    from torchrl_dali.envs import TASKS, make_env

    lines.append(f"torch {torch.__version__}; dm_control rendering backend {_render.BACKEND}")
    for task in TASKS:
        for modality in ("featurized", "pixels"):
            start = time.perf_counter()
            env = make_env(task, modality=modality, seed=0, image_size=64)
            td = env.rollout(steps, break_when_any_done=False)
            key = "observation" if modality == "featurized" else "pixels"
            value = td["next", key]
            if value.shape[0] != steps or not torch.isfinite(value).all():
                raise RuntimeError(f"{task} {modality}: {key} has shape {tuple(value.shape)} or non-finite values")
            if modality == "pixels" and (value.shape[-3:] != (3, 64, 64) or value.std() == 0):
                raise RuntimeError(f"{task} pixels: frames {tuple(value.shape)} with std {float(value.std())}")
            reward = td["next", "reward"]
            env.close()
            lines.append(
                f"{task:>18} {modality:>10}: {key} {tuple(value.shape)}, reward sum {float(reward.sum()):.3f}, "
                f"{time.perf_counter() - start:.1f} s"
            )
    left_out = [
        m for m in ("labmaze", "mujoco.studio", "mujoco_studio_wasm", "gymnasium", "rliable") if m in sys.modules
    ]
    if left_out:  # (importable only where this Python has them itself: the device does not)
        raise RuntimeError(f"the tasks imported {left_out}, which the bundle leaves out")
    return lines


def check(python: str, wheels: Path) -> int:
    """Installs the bundle for ``python`` in a fresh folder and steps the tasks there; returns its exit status."""
    with tempfile.TemporaryDirectory(prefix="gpu_bundle_site_") as site:
        seconds = install_bundle(python, wheels, Path(site))
        print(f"installed {len(list(Path(wheels).glob('*.whl')))} wheels into {site} in {seconds:.1f} s")
        env = dict(os.environ, PYTHONPATH=os.pathsep.join([site, str(ROOT)]), PYTHONNOUSERSITE="1")
        env.setdefault("MUJOCO_GL", "egl")
        command = [python, __file__, "--step-tasks", site]
        return subprocess.run(command, cwd=ROOT, env=env).returncode


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--root", type=Path, default=ROOT, help="the checkout that travels (default this one)")
    parser.add_argument("--out", type=Path, help="the wheels' folder (default ROOT/.whl)")
    parser.add_argument("--gl-out", type=Path, help="the GL packages' folder (default ROOT/.gl)")
    parser.add_argument("--cache", type=Path, help="downloads, kept (default ROOT/build/gpu_bundle)")
    parser.add_argument("--no-gl", action="store_true", help="leave the EGL / OpenGL loader packages out")
    parser.add_argument("--limit-mib", type=float, default=LIMIT_MIB, help=f"default {LIMIT_MIB}")
    parser.add_argument("--sizes-only", action="store_true", help="download nothing: size what is there")
    parser.add_argument("--check", metavar="PYTHON", help="a Python 3.12 to install the bundle for and check")
    parser.add_argument("--pip-python", default=sys.executable, help="the Python whose pip downloads")
    parser.add_argument("--step-tasks", metavar="SITE", help=argparse.SUPPRESS)
    args = parser.parse_args(argv)
    if args.step_tasks:
        for line in step_tasks(Path(args.step_tasks)):
            print(line, flush=True)
        return 0
    if args.limit_mib <= 0:
        parser.error(f"--limit-mib must be positive, got {args.limit_mib}")
    args.out = args.out or args.root / ".whl"
    args.gl_out = args.gl_out or args.root / ".gl"
    args.cache = args.cache or args.root / "build" / "gpu_bundle"

    if not args.sizes_only:
        rows = build_wheels(args.cache, args.out, args.pip_python)
        print(f"{'wheel':>80} {'downloaded':>10} {'bundled':>10}")
        for row in rows:
            print(f"{row['wheel']:>80} {row['downloaded'] / MIB:7.2f} MiB {row['bundled'] / MIB:7.2f} MiB")
            if row["note"]:
                print(f"{'':>10}{row['note']}")
        for name, why in LEFT_OUT.items():
            print(f"left out: {name}: {why}")
        if args.no_gl:
            if args.gl_out.is_dir():
                shutil.rmtree(args.gl_out)
        else:
            debs = download_gl(args.gl_out)
            print(f"{args.gl_out.name}/: " + ", ".join(p.name for p in debs))
    carried = [args.out] + ([] if args.no_gl else [args.gl_out])
    text, ok = size_report(travelling_sizes(args.root, carried), args.limit_mib)
    print("what one device call sends:")
    print(text)
    status = 0 if ok else 1
    if args.check:
        code = check(args.check, args.out)
        print(f"check with {args.check}: {'ok' if code == 0 else f'FAILED (exit {code})'}")
        status = status or (1 if code else 0)
    return status


if __name__ == "__main__":
    sys.exit(main())
