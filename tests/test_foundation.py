"""The extension installs, registers and unregisters cleanly; ml/ lives without bpy; one CLI."""

import json
import textwrap
import zipfile

import os
import subprocess

from conftest import blender45_python, run_python

INSTALL_ROUND_TRIP = textwrap.dedent(
    """
    import json, os, sys, bpy, addon_utils
    if os.environ.get('SSNRB_TEST_ZIP'):  # built by the parent (the bpy 4.5 venv has no checkout package)
        zip_path = os.environ['SSNRB_TEST_ZIP']
    else:
        from ssnrb.extension_zip import build_extension_zip
        zip_path = build_extension_zip(sys.argv[1] if len(sys.argv) > 1 else {out!r})
    before = set(dir(bpy.types))
    result = bpy.ops.extensions.package_install_files(filepath=str(zip_path), repo='user_default',
                                                      enable_on_install=True)
    module_name = 'bl_ext.user_default.ssnrb'
    module = sys.modules[module_name]
    class_objects = module.classes()
    classes = [c.__name__ for c in class_objects]
    registered = [c.__name__ for c in class_objects if c.is_registered]
    has_props = hasattr(bpy.types.Object, 'ssnrb') and hasattr(bpy.types.Scene, 'ssnrb')
    scene = bpy.context.scene
    obj = bpy.data.objects[0] if bpy.data.objects else None
    role_roundtrip = None
    if obj is not None:
        obj.ssnrb.role = 'REFRACTIVE'
        role_roundtrip = obj.ssnrb.role
    help_code = module._cli(['--help'])
    handle_live = module._cli_handle is not None
    addon_utils.disable(module_name, default_set=True)
    after = set(dir(bpy.types))
    print('RESULT' + json.dumps(dict(
        install=sorted(result), classes=classes, registered=registered, has_props=has_props,
        role=role_roundtrip, help_code=help_code, handle_live=handle_live,
        leaked=[c.__name__ for c in class_objects if c.is_registered],
        props_left=hasattr(bpy.types.Object, 'ssnrb') or hasattr(bpy.types.Scene, 'ssnrb'),
        handle_after=module._cli_handle is not None,
        new_types=sorted(after - before), blender=bpy.app.version_string,
    )))
    sys.stdout.flush()
    os._exit(0)  # bpy 4.5 can deadlock at exit (ssnrb/__main__.py)
    """
)


def _result(proc):
    for line in proc.stdout.splitlines():
        if line.startswith("RESULT"):
            return json.loads(line[len("RESULT"):])
    raise AssertionError(f"no result\nstdout:\n{proc.stdout[-3000:]}\nstderr:\n{proc.stderr[-3000:]}")


def test_zip_excludes_development_files(tmp_path):
    proc = run_python(f"from ssnrb.extension_zip import build_extension_zip; print(build_extension_zip({str(tmp_path)!r}))")
    assert proc.returncode == 0, proc.stderr
    names = zipfile.ZipFile(proc.stdout.strip().splitlines()[-1]).namelist()
    assert "blender_manifest.toml" in names and "__init__.py" in names
    assert "ml/__init__.py" in names and "operators/__init__.py" in names
    development = ("tests", "bench", ".ci", ".venv", ".venv-blender45", "tools", ".git")
    forbidden = [n for n in names if n.split("/")[0] in development
                 or "__pycache__" in n or n in ("run", "requirements.lock", "requirements-blender45.lock")]
    assert forbidden == []


def test_install_enable_disable_leaves_nothing(tmp_path):
    code = INSTALL_ROUND_TRIP.format(out=str(tmp_path / "dist"))
    proc = run_python(code, env_extra={"BLENDER_USER_EXTENSIONS": str(tmp_path / "ext"),
                                       "BLENDER_USER_CONFIG": str(tmp_path / "config")})
    result = _result(proc)
    assert result["install"] == ["FINISHED"]
    assert len(result["classes"]) >= 5
    assert result["registered"] == result["classes"]
    assert result["has_props"] and result["handle_live"]
    assert result["help_code"] == 0
    assert result["role"] in (None, "REFRACTIVE")
    assert result["leaked"] == [] and not result["props_left"] and not result["handle_after"]
    assert result["new_types"] == []


def test_install_enable_disable_leaves_nothing_under_blender_4_5(tmp_path):
    from ssnrb.extension_zip import build_extension_zip

    python = blender45_python()
    env = {k: v for k, v in os.environ.items() if k != "PYTHONPATH"}
    env.update(BLENDER_USER_EXTENSIONS=str(tmp_path / "ext"), BLENDER_USER_CONFIG=str(tmp_path / "config"),
               SSNRB_TEST_ZIP=str(build_extension_zip(tmp_path / "dist", log=lambda line: None)))
    proc = subprocess.run([python, "-c", INSTALL_ROUND_TRIP.format(out="unused")], capture_output=True, text=True,
                          env=env, timeout=300)
    result = _result(proc)
    assert result["blender"].startswith("4.5")
    assert result["install"] == ["FINISHED"] and result["registered"] == result["classes"]
    assert result["has_props"] and result["handle_live"] and result["help_code"] == 0
    assert result["leaked"] == [] and not result["props_left"] and not result["handle_after"]
    assert result["new_types"] == []


def test_ml_imports_without_bpy():
    code = textwrap.dedent(
        """
        import sys, importlib, pkgutil
        class NoBlender:
            def find_spec(self, name, path=None, target=None):
                if name == 'bpy' or name.startswith('bpy.') or name in ('mathutils', 'bmesh'):
                    raise ImportError('bpy is blocked in this test')
        sys.meta_path.insert(0, NoBlender())
        import ssnrb.ml
        names = [m.name for m in pkgutil.walk_packages(ssnrb.ml.__path__, 'ssnrb.ml.')]
        for name in names:
            importlib.import_module(name)
        assert 'bpy' not in sys.modules
        print('IMPORTED', len(names), sorted(names))
        """
    )
    proc = run_python(code)
    assert proc.returncode == 0, proc.stderr
    assert "IMPORTED" in proc.stdout


def test_cli_handler_help_returns_zero(capsys):
    import ssnrb

    assert ssnrb._cli(["--help"]) == 0
    assert "export" in capsys.readouterr().out
    assert ssnrb._cli(["export", "--help"]) == 0
    assert ssnrb._cli(["no-such-verb"]) == 2


def test_python_m_ssnrb_help():
    proc = run_python("import runpy, sys; sys.argv=['ssnrb','--help']; runpy.run_module('ssnrb', run_name='__main__')")
    assert "usage: python -m ssnrb" in proc.stdout


def test_child_processes_start_without_a_shell(repo):
    """Every child is started from an argument list: no shell=True, os.system or os.popen."""
    offenders = []
    for path in repo.rglob("*.py"):
        if {".venv", ".venv-blender45"} & set(path.parts) or path.name == "test_foundation.py":
            continue
        text = path.read_text()
        for needle in ("shell=True", "os.system(", "os.popen(", "subprocess.getoutput(", "subprocess.getstatusoutput("):
            if needle in text:
                offenders.append(f"{path.relative_to(repo)}: {needle}")
    assert offenders == []
