"""The extension skeleton: manifest passes Blender's validator, the root shim is lazy, and the
add-on registers in real Blender (the bpy module)."""

import importlib.util
import subprocess
import sys
from pathlib import Path

import pytest

REPO = Path(__file__).resolve().parents[1]


def _bpy_dir() -> Path:
    spec = importlib.util.find_spec("bpy")
    if spec is None or not spec.submodule_search_locations:
        pytest.skip("bpy (Blender as a module) is not installed: pip install bpy==5.0.1")
    return Path(list(spec.submodule_search_locations)[0])


def _run(code: str, **kwargs) -> subprocess.CompletedProcess:
    return subprocess.run([sys.executable, "-c", code], cwd=REPO, capture_output=True, text=True, timeout=300, **kwargs)


def test_manifest_passes_blenders_validator():
    tool = next(_bpy_dir().glob("*/scripts/addons_core/bl_pkg/cli/blender_ext.py"))
    result = subprocess.run([sys.executable, str(tool), "validate", str(REPO)], capture_output=True, text=True, timeout=120)
    assert result.returncode == 0 and "Success" in result.stdout, result.stdout + result.stderr


def test_root_shim_imports_without_bpy():
    code = (
        "import importlib.util, sys\n"
        "spec = importlib.util.spec_from_file_location('noisetail', 'REPO/__init__.py', submodule_search_locations=['REPO'])\n"
        "module = importlib.util.module_from_spec(spec); sys.modules['noisetail'] = module; spec.loader.exec_module(module)\n"
        "import noisetail.noisetail_addon.core.body, noisetail.noisetail_addon.core.layouts\n"
        "assert callable(module.register) and 'bpy' not in sys.modules, sorted(sys.modules)\n"
        "print('ok')\n"
    ).replace("REPO", str(REPO))
    result = _run(code)
    assert result.returncode == 0 and "ok" in result.stdout, result.stderr


def test_core_never_imports_bpy():
    for path in (REPO / "noisetail_addon").rglob("*.py"):
        if "blender" in path.relative_to(REPO / "noisetail_addon").parts:
            continue
        text = path.read_text()
        assert "import bpy" not in text and "from bpy" not in text, f"{path} imports bpy outside blender/"


def test_addon_registers_in_blender():
    _bpy_dir()
    code = (
        "import bpy, noisetail_addon\n"
        "noisetail_addon.register()\n"
        "assert hasattr(bpy.types, 'NOISETAIL_PT_main')\n"
        "noisetail_addon.unregister()\n"
        "assert not hasattr(bpy.types, 'NOISETAIL_PT_main')\n"
        "print('registered ok')\n"
    )
    result = _run(code)
    assert result.returncode == 0 and "registered ok" in result.stdout, result.stdout + result.stderr


def test_cli_help_lists_subcommands():
    result = subprocess.run([sys.executable, "-m", "noisetail_addon", "--help"], cwd=REPO, capture_output=True, text=True)
    assert result.returncode == 0
    for command in ("body", "layout"):
        assert command in result.stdout
    result = subprocess.run([sys.executable, "-m", "noisetail_addon", "body", "--help"], cwd=REPO, capture_output=True, text=True)
    assert "info" in result.stdout and "preview" in result.stdout
