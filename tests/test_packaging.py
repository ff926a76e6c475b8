"""The code folders install as sub-packages of `zenpref`, editable installs included."""

import subprocess
import sys
from pathlib import Path

import tomllib

ROOT = Path(__file__).resolve().parents[1]


def run_python(code, cwd):
    return subprocess.run([sys.executable, "-c", code], cwd=cwd, capture_output=True, text=True, timeout=120)


def test_every_code_folder_is_mapped_under_zenpref():
    meta = tomllib.loads((ROOT / "pyproject.toml").read_text())
    mapping = meta["tool"]["setuptools"]["package-dir"]
    for folder in ("actors", "learner", "reward_service", "oracle", "common"):
        assert mapping[f"zenpref.{folder}"] == folder
        assert f"zenpref.{folder}" in meta["tool"]["setuptools"]["packages"]
    # Sub-folders that are packages must be listed too, or a non-editable install drops them.
    for init in ROOT.glob("*/*/__init__.py"):
        if init.parts[-3] in mapping.values():
            assert f"zenpref.{init.parts[-3]}.{init.parts[-2]}" in meta["tool"]["setuptools"]["packages"]


def test_editable_install_sees_new_files_and_edits(tmp_path):
    probe = ROOT / "common" / "_editable_probe.py"
    try:
        probe.write_text("VALUE = 1\n")
        out = run_python("from zenpref.common._editable_probe import VALUE; print(VALUE)", tmp_path)
        assert out.stdout.strip() == "1", out.stderr
        probe.write_text("VALUE = 2\n")
        out = run_python("from zenpref.common._editable_probe import VALUE; print(VALUE)", tmp_path)
        assert out.stdout.strip() == "2", out.stderr
    finally:
        probe.unlink(missing_ok=True)


def test_nothing_generic_lands_at_the_top_of_site_packages(tmp_path):
    out = run_python(
        "import importlib.util as u; print(u.find_spec('common'), u.find_spec('learner'))", tmp_path
    )
    assert out.stdout.strip() == "None None"
    out = run_python("import zenpref.common, zenpref.actors, zenpref.oracle; print('ok')", tmp_path)
    assert out.stdout.strip() == "ok", out.stderr


def test_console_script_is_installed():
    exe = Path(sys.executable).parent / "zenpref"
    out = subprocess.run([str(exe), "--help"], capture_output=True, text=True, timeout=120)
    assert out.returncode == 0 and "run" in out.stdout


def test_a_built_wheel_carries_the_labelling_page(tmp_path):
    import zipfile

    build = [sys.executable, "-m", "pip", "wheel", "-q", "--no-deps", "--no-build-isolation"]
    out = subprocess.run([*build, "-w", tmp_path, "."], cwd=ROOT, capture_output=True, text=True, timeout=300)
    assert out.returncode == 0, out.stderr[-2000:]
    (wheel,) = tmp_path.glob("zenpref-*.whl")
    names = zipfile.ZipFile(wheel).namelist()
    assert "zenpref/oracle/static/label.html" in names and "zenpref/oracle/web.py" in names
