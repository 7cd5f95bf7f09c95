"""Packaging and the installed extension, in real Blender (the bpy module).

- The zip is built with Blender's own tool (``noisetail_addon.build``). The install test builds it
  WITHOUT wheels so it runs offline (CI may have no network); scipy and onnxruntime come from the
  test venv instead. The wheel-bundling build is tested separately and skips (with a message)
  when PyPI cannot be reached.
- The installed zip is exercised in a child process with ``BLENDER_USER_RESOURCES`` pointing at a
  temporary folder (set before bpy is imported): install with
  ``extensions.package_install_files``, import a take through the operator, solve a few frames
  (``core.pipeline`` when the installed package has it, else a synthetic stand-in solve -- the
  result says which), check bones, keys and world positions, save, reload, check again. The
  child never imports the repository's ``noisetail_addon``.
"""

import importlib
import importlib.util
import json
import os
import subprocess
import sys
import zipfile
from pathlib import Path

import numpy as np
import pytest

REPO = Path(__file__).resolve().parents[1]
TESTS = Path(__file__).resolve().parent
PACKAGE = "bl_ext.user_default.noisetail"


def _need_bpy():
    if importlib.util.find_spec("bpy") is None:
        pytest.skip("bpy (Blender as a module) is not installed: pip install bpy==5.0.1")


def _build(tmp, with_wheels):
    from noisetail_addon import build

    zips = build.build(["linux-x64"], with_wheels=with_wheels, out_dir=tmp / "dist", stage_dir=tmp / "stage")
    assert [z.name for z in zips] == ["noisetail-0.1.0-linux_x64.zip"], zips
    return zips[0]


def _zip_names(path):
    with zipfile.ZipFile(path) as archive:
        return archive.namelist()


@pytest.fixture(scope="module")
def offline_zip(tmp_path_factory):
    _need_bpy()
    return _build(tmp_path_factory.mktemp("zip_offline"), with_wheels=False)


def test_zip_without_wheels_ships_the_add_on_only(offline_zip):
    names = _zip_names(offline_zip)
    assert "blender_manifest.toml" in names and "__init__.py" in names
    assert "noisetail_addon/blender/operators.py" in names and "noisetail_addon/assets/bodies/anny24.npz" in names
    assert not [n for n in names if n.startswith(("training/", "tests/", "wheels/", "benchmarks/", "scripts/"))]
    assert not [n for n in names if "__pycache__" in n or n.endswith(".pyc")]
    # the committed manifest is not touched by the build
    assert "wheels" not in (REPO / "blender_manifest.toml").read_text()


def run_installed_child(zip_path, tmp, timeout=600):
    resources = tmp / "blender_user"
    resources.mkdir(exist_ok=True)
    env = {k: v for k, v in os.environ.items() if k != "PYTHONPATH"}
    env["BLENDER_USER_RESOURCES"] = str(resources)
    result = subprocess.run([sys.executable, __file__, "installed", str(zip_path), str(tmp)], cwd=tmp,
                            capture_output=True, text=True, timeout=timeout, env=env)
    lines = [line for line in result.stdout.splitlines() if line.startswith("RESULT ")]
    assert result.returncode == 0 and lines, f"installed child failed:\n{result.stdout[-4000:]}\n{result.stderr[-6000:]}"
    return json.loads(lines[-1][len("RESULT "):])


def test_installed_zip_imports_solves_bakes_and_reloads(offline_zip, tmp_path):
    result = run_installed_child(offline_zip, tmp_path)
    print(json.dumps(result))
    assert result["installed_from"].startswith(str(tmp_path))
    for stage in ("built", "reloaded"):
        assert result[stage]["joint_error_m"] < 1e-4 and result[stage]["key_error"] < 1e-5
    assert result["solver"] in {"pipeline", "synthetic"}


def _pypi_reachable() -> str | None:
    """None when pip can download a wheel, else the reason (for the skip message)."""
    probe = subprocess.run(
        [sys.executable, "-m", "pip", "download", "--no-deps", "--only-binary", ":all:", "--python-version", "3.11",
         "--platform", "any", "--dest", str(Path(os.environ.get("TMPDIR", "/tmp")) / "noisetail_pip_probe"),
         "--no-cache-dir", "--quiet", "--timeout", "10", "--retries", "1", "flatbuffers"],
        capture_output=True, text=True, timeout=120)
    return None if probe.returncode == 0 else (probe.stderr.strip().splitlines() or ["pip download failed"])[-1]


def test_zip_with_wheels_bundles_scipy_and_onnxruntime_but_not_numpy(tmp_path):
    _need_bpy()
    reason = _pypi_reachable()
    if reason is not None:
        pytest.skip(f"PyPI is unreachable, so wheels cannot be downloaded ({reason}); the offline zip is tested")
    zip_path = _build(tmp_path, with_wheels=True)
    names = _zip_names(zip_path)
    wheels = [n for n in names if n.startswith("wheels/")]
    assert any(n.startswith("wheels/scipy-") for n in wheels) and any(n.startswith("wheels/onnxruntime-") for n in wheels)
    assert not [n for n in wheels if n.startswith("wheels/numpy")]
    assert all("manylinux" in n or n.endswith("-any.whl") for n in wheels), wheels
    with zipfile.ZipFile(zip_path) as archive:
        manifest = archive.read("blender_manifest.toml").decode()
    assert 'platforms = ["linux-x64"]' in manifest and all(f'"./{w}"' in manifest for w in wheels)
    assert not [n for n in names if n.startswith(("training/", "tests/"))]


# ============================================================================ child
def child_installed(zip_path, tmp):
    import bpy

    sys.path.insert(0, str(TESTS))
    import test_blender_scene as checks

    tmp = Path(tmp)
    assert os.path.realpath(bpy.utils.resource_path("USER")) == os.path.realpath(os.environ["BLENDER_USER_RESOURCES"])
    assert bpy.ops.extensions.package_install_files(filepath=zip_path, repo="user_default",
                                                    enable_on_install=True) == {"FINISHED"}
    assert PACKAGE in bpy.context.preferences.addons.keys()
    nt = importlib.import_module(f"{PACKAGE}.noisetail_addon")
    out = {"installed_from": nt.__file__}
    operators = checks.sub(nt, "blender.operators")
    scene_build = checks.sub(nt, "blender.scene_build")
    body = checks.sub(nt, "core.body").load_body(None)

    has_pipeline = importlib.util.find_spec(f"{nt.__name__}.core.pipeline") is not None
    if has_pipeline:  # a labeled take: AUTO solves it with the shipped model (without one, from its labels)
        checks.synthetic_labeled_take(nt, body, tmp / "take.c3d", num_frames=24, seed=5)
    else:
        checks.synthetic_take(nt, body, tmp / "take.c3d", num_frames=24, seed=5)
    assert bpy.ops.noisetail.import_take(filepath=str(tmp / "take.c3d")) == {"FINISHED"}
    scene = bpy.context.scene
    scene.noisetail.use_frame_range = True
    scene.noisetail.frame_start, scene.noisetail.frame_end = 3, 10   # take frames 2..9

    out["solver"] = "synthetic"
    if has_pipeline:
        try:
            assert bpy.ops.noisetail.solve() == {"FINISHED"}
            out["solver"] = "pipeline"
        except RuntimeError as exc:  # e.g. no landmark model shipped yet
            out["pipeline_error"] = str(exc)
    if out["solver"] == "synthetic":
        def stand_in(request, progress, cancel):
            frames = np.arange(request.take.num_frames)[request.frames]
            motion = checks.sub(nt, "blender.motion").synthetic_motion(body, num_frames=len(frames), fps=120.0,
                                                                       seed=6, num_landmarks=20)
            motion.frames = frames
            for i in range(len(frames)):
                progress(i + 1, len(frames))
            return motion, body

        operators.SOLVE_FUNCTION = stand_in
        assert bpy.ops.noisetail.solve() == {"FINISHED"}
    arm = operators.result_armature(bpy.context)
    motion, _ = scene_build.load_solve_data(arm.noisetail.solve_data)
    frames = list(motion.frames[motion.solved][[0, -1]])
    out["built"] = checks.check_result(nt, scene, arm, arm.noisetail.body_object, motion, body,
                                       arm.noisetail.start_frame, frames)
    names = (arm.name, arm.noisetail.body_object.name)
    bpy.ops.wm.save_as_mainfile(filepath=str(tmp / "installed.blend"))
    bpy.ops.wm.open_mainfile(filepath=str(tmp / "installed.blend"))
    scene = bpy.context.scene
    arm, body_obj = bpy.data.objects[names[0]], bpy.data.objects[names[1]]
    out["reloaded"] = checks.check_result(nt, scene, arm, body_obj, motion, body, arm.noisetail.start_frame, frames)
    assert "noisetail_addon" not in sys.modules, "the child must test the installed copy only"
    print("RESULT " + json.dumps(out))


if __name__ == "__main__":
    {"installed": child_installed}[sys.argv[1]](*sys.argv[2:])
