"""Package the Blender extension: ``python -m noisetail_addon.build [--platforms linux-x64 ...]``.

Steps:
1. Wheels. For each platform, ``pip download --only-binary :all: --platform TAG... --python-version
   3.11 --no-deps`` of scipy, onnxruntime and onnxruntime's own requirements (never numpy: Blender
   ships it) into ``wheels/`` (git-ignored). Versions are pinned to the ones installed here (the
   versions the tests ran with) when available.
2. Stage. Copy exactly what ships -- the root ``__init__.py`` shim, ``noisetail_addon/`` (no
   ``training/``, ``tests/``, caches) and the chosen wheels -- into ``build/extension/`` with a
   *generated* ``blender_manifest.toml``: the committed manifest plus ``platforms = [...]`` and
   ``wheels = [...]``. The committed manifest is never rewritten.
3. Build with Blender's own tool (``blender_ext.py validate`` then ``build --split-platforms``, run
   with this Python), one zip per platform in ``dist/``, and check that no zip contains
   ``training/`` or ``tests/``.

``--no-wheels`` builds the same zips without wheels (offline, or where scipy/onnxruntime are
already importable, e.g. the test venv).
"""

from __future__ import annotations

import argparse
import importlib.metadata
import importlib.util
import re
import shutil
import subprocess
import sys
import zipfile
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]
MANIFEST = REPO / "blender_manifest.toml"
WHEELS_DIR = REPO / "wheels"
STAGE_DIR = REPO / "build" / "extension"
DIST_DIR = REPO / "dist"
PYTHON_VERSION = "3.11"  # Blender 4.2 - 5.0
# Bundled cp311 wheels cannot install into Blender 5.1+ (Python 3.13), so a zip with wheels says
# so (``blender_version_max`` is exclusive) unless the committed manifest sets its own bound.
BLENDER_VERSION_MAX_WITH_WHEELS = "5.1.0"

# Blender platform -> pip --platform tags (newest first; pip takes any of them).
PLATFORM_TAGS = {
    "linux-x64": ["manylinux_2_28_x86_64", "manylinux_2_27_x86_64", "manylinux_2_17_x86_64", "manylinux2014_x86_64"],
    "linux-arm64": ["manylinux_2_28_aarch64", "manylinux_2_17_aarch64", "manylinux2014_aarch64"],
    "macos-arm64": ["macosx_14_0_arm64", "macosx_13_0_arm64", "macosx_12_0_arm64", "macosx_11_0_arm64"],
    "macos-x64": ["macosx_14_0_x86_64", "macosx_13_0_x86_64", "macosx_12_0_x86_64", "macosx_11_0_x86_64",
                  "macosx_10_15_x86_64", "macosx_10_9_x86_64"],
    "windows-x64": ["win_amd64"],
    "windows-arm64": ["win_arm64"],
}
DEFAULT_PLATFORMS = ("linux-x64", "macos-arm64", "macos-x64", "windows-x64")
# What the run-time core needs beyond Blender's own Python + numpy.
PACKAGES = ("scipy", "onnxruntime")
# onnxruntime's declared requirements (used when it is not installed here to read them from).
FALLBACK_REQUIREMENTS = {"onnxruntime": ["flatbuffers", "packaging", "protobuf"], "scipy": []}
NEVER = {"numpy"}  # Blender ships numpy; a second copy would break bpy
SHIPPED_ROOT_FILES = ("__init__.py", "README.md", "LICENSE", "NOTICE.md")
FORBIDDEN_IN_ZIP = ("training/", "tests/")


def blender_ext_tool() -> Path:
    spec = importlib.util.find_spec("bpy")
    if spec is None or not spec.submodule_search_locations:
        raise SystemExit("error: Blender's extension tool ships inside the bpy module: pip install bpy==5.0.1")
    found = sorted(Path(list(spec.submodule_search_locations)[0]).glob("*/scripts/addons_core/bl_pkg/cli/blender_ext.py"))
    if not found:
        raise SystemExit("error: blender_ext.py not found inside the bpy module")
    return found[-1]


def _requirement_name(requirement: str) -> str | None:
    if ";" in requirement and "extra ==" in requirement.split(";", 1)[1]:
        return None  # optional extras are not needed at run time
    match = re.match(r"\s*([A-Za-z0-9_.\-]+)", requirement)
    return match.group(1).lower().replace("_", "-") if match else None


def packages_to_ship() -> list[tuple[str, str | None]]:
    """(name, pinned version or None) for the packages and their requirements, minus numpy."""
    names: list[str] = []
    for package in PACKAGES:
        names.append(package)
        try:
            requirements = importlib.metadata.requires(package) or []
            deps = [n for n in (_requirement_name(r) for r in requirements) if n]
        except importlib.metadata.PackageNotFoundError:
            deps = FALLBACK_REQUIREMENTS.get(package, [])
        names.extend(deps)
    out, seen = [], set()
    for name in names:
        if name in NEVER or name in seen:
            continue
        seen.add(name)
        try:
            version = importlib.metadata.version(name)
        except importlib.metadata.PackageNotFoundError:
            version = None
        out.append((name, version))
    return out


def download_wheels(platform: str, packages, dest: Path, verbose: bool = False) -> list[Path]:
    """One ``pip download --no-deps`` per package for ``platform``; raises RuntimeError on failure."""
    dest.mkdir(parents=True, exist_ok=True)
    wheels = []
    for name, version in packages:
        spec = f"{name}=={version}" if version else name
        command = [sys.executable, "-m", "pip", "download", "--only-binary", ":all:", "--no-deps",
                   "--python-version", PYTHON_VERSION, "--implementation", "cp", "--dest", str(dest), "--quiet"]
        for tag in PLATFORM_TAGS[platform]:
            command += ["--platform", tag]
        before = set(dest.glob("*.whl"))
        result = subprocess.run(command + [spec], capture_output=True, text=True)
        if result.returncode != 0 and version and "No matching distribution" in result.stderr:
            # The pinned version has no wheel for this platform (onnxruntime stopped shipping
            # macOS x86_64 wheels after 1.23): take the newest one that exists for it.
            print(f"  {platform}: no {spec} wheel; using the newest {name} available for {platform}")
            version = None
            result = subprocess.run(command + [name], capture_output=True, text=True)
        if result.returncode != 0:
            raise RuntimeError(f"pip download {name} for {platform} failed (leave {platform} out with "
                               f"--platforms):\n{result.stderr.strip()[-2000:]}")
        key = name.lower().replace("-", "_")
        matches = [w for w in dest.glob("*.whl") if w.name.lower().startswith(key + "-")
                   and (version is None or f"-{version}-" in w.name)]
        matches = [w for w in matches if _wheel_fits(w.name, platform)]
        if not matches:
            raise RuntimeError(f"pip download {spec} for {platform} produced no wheel (new: "
                               f"{sorted(p.name for p in set(dest.glob('*.whl')) - before)})")
        wheels.append(sorted(matches)[-1])
        if verbose:
            print(f"  {platform}: {wheels[-1].name}")
    return wheels


def _wheel_fits(filename: str, platform: str) -> bool:
    tag = Path(filename).stem.split("-")[-1]
    if tag == "any":
        return True
    system, _, arch = platform.partition("-")
    tags = tag.split(".")
    arch_names = {"x64": ("x86_64", "amd64", "universal2"), "arm64": ("arm64", "aarch64", "universal2")}[arch]
    systems = {"linux": ("manylinux", "musllinux", "linux"), "macos": ("macosx",), "windows": ("win",)}[system]
    return any(t.startswith(systems) and t.endswith(arch_names) for t in tags)


def generated_manifest(platforms: list[str], wheels: list[str]) -> str:
    """The committed manifest with ``platforms`` and ``wheels`` inserted as top-level keys."""
    text = MANIFEST.read_text()
    lines = text.splitlines(keepends=True)
    cut = next((i for i, line in enumerate(lines) if line.lstrip().startswith("[")), len(lines))
    extra = ["\n# Generated by noisetail_addon/build.py (the committed manifest has no wheels).\n"]
    extra.append("platforms = [" + ", ".join(f'"{p}"' for p in platforms) + "]\n")
    if wheels and not re.search(r"^\s*blender_version_max\s*=", text, flags=re.M):
        extra.append(f'blender_version_max = "{BLENDER_VERSION_MAX_WITH_WHEELS}"  # cp311 wheels\n')
    if wheels:
        extra.append("wheels = [\n" + "".join(f'  "./wheels/{w}",\n' for w in wheels) + "]\n")
    extra.append("\n")
    return "".join(lines[:cut]) + "".join(extra) + "".join(lines[cut:])


def stage(platforms: list[str], wheels: list[Path], stage_dir: Path = STAGE_DIR) -> Path:
    if stage_dir.exists():
        if any(stage_dir.iterdir()) and not (stage_dir / "blender_manifest.toml").exists():
            raise RuntimeError(f"refusing to clear {stage_dir}: it is not a NoiseTail staging folder")
        shutil.rmtree(stage_dir)
    stage_dir.mkdir(parents=True)
    for name in SHIPPED_ROOT_FILES:
        if (REPO / name).exists():
            shutil.copy2(REPO / name, stage_dir / name)
    shutil.copytree(REPO / "noisetail_addon", stage_dir / "noisetail_addon",
                    ignore=shutil.ignore_patterns("__pycache__", "*.pyc", ".*"))
    if wheels:
        (stage_dir / "wheels").mkdir()
        for wheel in wheels:
            shutil.copy2(wheel, stage_dir / "wheels" / wheel.name)
    (stage_dir / "blender_manifest.toml").write_text(generated_manifest(platforms, sorted({w.name for w in wheels})))
    return stage_dir


def run_tool(*args: str) -> str:
    result = subprocess.run([sys.executable, str(blender_ext_tool()), *args], capture_output=True, text=True)
    if result.returncode != 0:
        raise RuntimeError(f"blender_ext.py {' '.join(args)} failed:\n{result.stdout}{result.stderr}")
    return result.stdout


def check_zip(path: Path) -> list[str]:
    with zipfile.ZipFile(path) as archive:
        names = archive.namelist()
    bad = [n for n in names if any(n.startswith(f) or f"/{f}" in n for f in FORBIDDEN_IN_ZIP)]
    if bad:
        raise RuntimeError(f"{path.name} contains excluded paths: {bad[:5]}")
    if "blender_manifest.toml" not in names:
        raise RuntimeError(f"{path.name} has no blender_manifest.toml at its root")
    return names


def build(platforms: list[str], with_wheels: bool = True, out_dir: Path = DIST_DIR, verbose: bool = False,
          stage_dir: Path = STAGE_DIR, wheels_dir: Path = WHEELS_DIR) -> list[Path]:
    """Download wheels (unless ``with_wheels`` is False), stage, validate and build; returns the zips."""
    unknown = [p for p in platforms if p not in PLATFORM_TAGS]
    if unknown:
        raise ValueError(f"unknown platform(s) {unknown}; known: {', '.join(PLATFORM_TAGS)}")
    wheels: list[Path] = []
    if with_wheels:
        packages = packages_to_ship()
        print("wheels: " + ", ".join(f"{n}=={v}" if v else n for n, v in packages))
        for platform in platforms:
            wheels += download_wheels(platform, packages, Path(wheels_dir) / platform, verbose=verbose)
    stage_dir = stage(platforms, wheels, Path(stage_dir))
    run_tool("validate", str(stage_dir))
    out_dir.mkdir(parents=True, exist_ok=True)
    before = {p: p.stat().st_mtime for p in out_dir.glob("*.zip")}
    output = run_tool("build", "--source-dir", str(stage_dir), "--output-dir", str(out_dir), "--split-platforms")
    if verbose:
        print(output)
    zips = sorted(p for p in out_dir.glob("*.zip") if p not in before or p.stat().st_mtime != before[p])
    for path in zips:
        check_zip(path)
        print(f"built {path} ({path.stat().st_size / 1e6:.1f} MB)")
    return zips


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(prog="python -m noisetail_addon.build", description=__doc__.split("\n\n")[0])
    parser.add_argument("--platforms", nargs="+", default=list(DEFAULT_PLATFORMS),
                        help=f"Blender platforms (default: {' '.join(DEFAULT_PLATFORMS)}; known: {' '.join(PLATFORM_TAGS)})")
    parser.add_argument("--no-wheels", action="store_true",
                        help="build without bundled wheels (offline; scipy/onnxruntime must already be importable)")
    parser.add_argument("--out", default=str(DIST_DIR), help="output folder for the zips (default: dist/)")
    parser.add_argument("--stage", default=str(STAGE_DIR), help="staging folder (default: build/extension/)")
    parser.add_argument("--verbose", action="store_true")
    args = parser.parse_args(argv)
    try:
        build(args.platforms, with_wheels=not args.no_wheels, out_dir=Path(args.out), verbose=args.verbose,
              stage_dir=Path(args.stage))
    except (RuntimeError, ValueError) as exc:
        print(f"error: {exc}", file=sys.stderr)
        return 1
    return 0


if __name__ == "__main__":
    sys.exit(main())
