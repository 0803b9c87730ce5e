"""First use of the command line without surprises: help and bad arguments at once (no JAX),
a bare ``jaxpt`` that explains itself, a persistent compilation cache, status and summary lines,
outputs that cannot be written found before rendering, environment errors with their own exit
status, plans that do not grow with spp, and Ctrl-C. Renders are tiny (8x8 or 16x16)."""

from __future__ import annotations

import errno
import json
import os
import re
import signal
import subprocess
import sys
import tempfile
import textwrap
import time
from pathlib import Path
from types import SimpleNamespace

import jax
import numpy as np
import pytest

import jaxpt
from jaxpt import read_image
from jaxpt.cli import main as cli
from jaxpt import options
from jaxpt.integrator import program_cache
from test_cli import _FakeSession, box_scene

ROOT = Path(jaxpt.__file__).resolve().parent.parent


def _env(**extra) -> dict:
    env = dict(os.environ)
    env["PYTHONPATH"] = str(ROOT) + (os.pathsep + env["PYTHONPATH"] if env.get("PYTHONPATH") else "")
    env.pop("JAXPT_TRACEBACK", None)
    env.update(extra)
    return env


def _run(*args: str, cwd: Path, timeout: float = 300, **env) -> subprocess.CompletedProcess:
    return subprocess.run([sys.executable, "-m", "jaxpt", *args], cwd=cwd, env=_env(**env),
                          capture_output=True, text=True, timeout=timeout)


# The command-line module on its own, in a fresh interpreter: the package's __init__ is not run
# (it imports nothing heavy either: test_bare_jaxpt_as_users_run_it runs it), so that this
# measures what jaxpt/cli/main.py itself imports.
_CLI_ALONE = textwrap.dedent("""
    import importlib.util, io, json, sys, time, types, contextlib
    t0 = time.perf_counter()
    spec = importlib.util.find_spec("jaxpt")
    pkg = types.ModuleType("jaxpt")
    pkg.__path__ = list(spec.submodule_search_locations)
    sys.modules["jaxpt"] = pkg
    from jaxpt.cli import main as cli
    out = {}
    for args in json.loads(sys.argv[1]):
        err = io.StringIO()
        with contextlib.redirect_stderr(err), contextlib.redirect_stdout(io.StringIO()):
            try:
                code = cli.main(args)
            except SystemExit as e:
                code = e.code
        out[" ".join(args)] = [code, err.getvalue()]
    out["seconds"] = time.perf_counter() - t0
    out["modules"] = sorted(m for m in sys.modules if m.split(".")[0] in ("jax", "jaxlib", "numpy"))
    print(json.dumps(out))
""")


def test_help_and_bad_arguments_import_no_jax(tmp_path):
    """``--help``, each command's help, argument errors and a bare ``jaxpt`` import neither JAX
    nor numpy and take well under half a second; a bare ``jaxpt`` prints the usage, exits 2 and
    renders nothing."""
    (tmp_path / "box.txt").write_text(box_scene("box.png"))
    cases = [["--help"], ["render", "--help"], ["grad", "--help"], ["converge", "--help"],
             ["render", "box.txt", "--spp", "0"], ["render", "box.txt", "--target-relmse", "-1"],
             ["render", "box.txt", "--resolution", "16x"], ["grad", "box.txt"],
             ["bogus-flag-only", "--x"], []]
    r = subprocess.run([sys.executable, "-c", _CLI_ALONE, json.dumps(cases)], cwd=tmp_path, env=_env(),
                       capture_output=True, text=True, timeout=60)
    assert r.returncode == 0, r.stderr
    out = json.loads(r.stdout)
    assert out["modules"] == [], out["modules"]
    assert out["seconds"] < 0.5, out["seconds"]
    assert [out[" ".join(a)][0] for a in cases] == [0, 0, 0, 0, 2, 2, 2, 2, 2, 2]
    assert "positive relMSE" in out["render box.txt --target-relmse -1"][1]
    bare = out[""][1]
    assert "usage: jaxpt" in bare and "no command given" in bare and "Exit status" in bare
    assert sorted(p.name for p in tmp_path.iterdir()) == ["box.txt"]  # nothing rendered, nothing cached


def test_cli_choices_are_the_renderers(capsys):
    """The command line's choices and defaults are jaxpt.options', and a bad value is refused
    with the library's own message (jaxpt.options.check)."""
    helps = cli._parser()._subparsers._group_actions[0].choices
    for command, flag, name in (("render", "--rng", "rng"), ("render", "--variant", "variant"),
                                ("render", "--filter", "filter"), ("render", "--reduction", "reduction"),
                                ("render", "--light-sampling", "light_sampling"),
                                ("converge", "--rng", "rng"), ("converge", "--variant", "variant"),
                                ("grad", "--gradient", "gradient")):
        action = next(a for a in helps[command]._actions if flag in a.option_strings)
        assert tuple(action.choices) == options.CHOICES[name], (command, flag)
        assert action.default == options.DEFAULTS[name], (command, flag)
        with pytest.raises(SystemExit):
            helps[command].parse_args([flag, "nope"])
        allowed = ", ".join(repr(v) for v in options.CHOICES[name])
        shown = "/".join(action.option_strings)  # --gradient/--method: the flag and its former name
        err = capsys.readouterr().err
        assert f"argument {shown}: unknown {name} 'nope'; expected one of {allowed}" in err
    rng = next(a for a in helps["render"]._actions if "--rng" in a.option_strings)
    assert all(name in rng.help for name in options.CHOICES["rng"])


def test_bare_jaxpt_as_users_run_it(tmp_path):
    """The real entry (``python -m jaxpt``): a bare call exits 2 with the usage and writes no file.
    The package's ``__init__`` loads its names on first use, so ``import jaxpt`` and
    ``import jaxpt.cli.main`` import no JAX and no numpy, ``jaxpt --help`` imports neither and answers
    in under half a second (the fastest of three runs, interpreter start included: 0.1-0.2 s on
    the 2-core test machine), and the public names still load when asked for."""
    t0 = time.perf_counter()
    r = _run(cwd=tmp_path, timeout=60)
    wall = time.perf_counter() - t0
    assert r.returncode == 2 and "usage: jaxpt" in r.stderr and r.stdout == ""
    assert list(tmp_path.iterdir()) == [] and wall < 30
    probe = ("import sys, jaxpt, jaxpt.cli.main; heavy = sorted(m for m in sys.modules if m.split('.')[0] in "
             "('jax', 'jaxlib', 'numpy')); print(heavy); assert not heavy")
    r = subprocess.run([sys.executable, "-c", probe], env=_env(), capture_output=True, text=True, timeout=60)
    assert r.returncode == 0, r.stdout + r.stderr
    r = subprocess.run([sys.executable, "-X", "importtime", "-m", "jaxpt", "--help"], env=_env(),
                       cwd=tmp_path, capture_output=True, text=True, timeout=60)
    assert r.returncode == 0 and "usage: jaxpt" in r.stdout
    imported = {ln.split("|")[-1].strip() for ln in r.stderr.splitlines() if ln.startswith("import time:")}
    assert "jax" not in imported and "numpy" not in imported
    walls = []
    for _ in range(3):
        t0 = time.perf_counter()
        r = subprocess.run([sys.executable, "-m", "jaxpt", "--help"], env=_env(), cwd=tmp_path,
                           capture_output=True, text=True, timeout=60)
        walls.append(time.perf_counter() - t0)
        assert r.returncode == 0 and "usage: jaxpt" in r.stdout
    assert min(walls) < 0.5, walls


def test_public_names_load_on_first_use():
    """Every name of ``jaxpt.__all__`` is there (``dir``, attribute, ``from jaxpt import``) and is
    the object its submodule defines; ``jaxpt.render`` stays the function after the submodule
    ``jaxpt.render`` is imported."""
    import importlib

    import jaxpt.render as _submodule  # noqa: F401  (the import that would rebind jaxpt.render)
    from jaxpt import load_scene, metrics, parameters, render, replace_parameters

    assert set(jaxpt.__all__) <= set(dir(jaxpt))
    assert callable(jaxpt.render) and render is jaxpt.render is sys.modules["jaxpt.render"].render
    assert metrics is sys.modules["jaxpt.metrics"] and load_scene.__module__ == "jaxpt.io.scene_file"
    assert parameters.__module__ == replace_parameters.__module__ == "jaxpt.params"
    for name in jaxpt.__all__:
        where = jaxpt._LAZY.get(name)
        if where:
            assert getattr(jaxpt, name) is getattr(importlib.import_module(where, "jaxpt"), name), name
    assert isinstance(jaxpt.__version__, str)
    with pytest.raises(AttributeError):
        jaxpt.no_such_name  # noqa: B018


def test_library_does_not_turn_on_the_cache(tmp_path, monkeypatch, capsys, jax_cache_defaults):
    """``jaxpt.render`` leaves JAX's persistent cache alone; ``cli.main`` in a process turns it on
    for the command only, then restores JAX's settings."""
    assert jax.config.jax_compilation_cache_dir is None
    (tmp_path / "box.txt").write_text(box_scene("box.exr", spp=2))
    monkeypatch.chdir(tmp_path)
    monkeypatch.setattr(cli, "RenderSession", _FakeSession)
    monkeypatch.setenv("JAXPT_CACHE_DIR", str(tmp_path / "cache"))
    seen = {}
    real_compile = _FakeSession.compile

    def compile_(self):
        seen["dir"] = jax.config.jax_compilation_cache_dir
        seen["min_secs"] = jax.config.jax_persistent_cache_min_compile_time_secs
        seen["programs"] = program_cache.directory()
        return real_compile(self)

    monkeypatch.setattr(_FakeSession, "compile", compile_)
    monkeypatch.setattr(_FakeSession, "passes", lambda self: iter(()))  # no Ctrl-C here
    assert cli.main(["render", "box.txt", "--json", "--quiet"]) == 0
    rep = json.loads(capsys.readouterr().out)
    assert seen == {"dir": str(tmp_path / "cache"), "min_secs": 0.0,
                    "programs": tmp_path / "cache" / cli.PROGRAMS_SUBDIR}
    assert rep["compilation_cache"] == str(tmp_path / "cache") and rep["compile_cached"] is False
    assert jax.config.jax_compilation_cache_dir is None
    assert jax.config.jax_persistent_cache_min_compile_time_secs == 1.0
    assert program_cache.directory() is None
    assert cli.main(["render", "box.txt", "--json", "--quiet", "--no-cache"]) == 0
    rep = json.loads(capsys.readouterr().out)
    assert rep["compilation_cache"] is None and rep["compile_cached"] is None
    assert seen["dir"] is None and seen["programs"] is None
    for off in ("", "0", "off", "OFF"):
        monkeypatch.setenv("JAXPT_CACHE_DIR", off)
        assert cli.cache_dir() is None
    monkeypatch.delenv("JAXPT_CACHE_DIR")
    monkeypatch.setenv("XDG_CACHE_HOME", str(tmp_path / "xdg"))
    assert cli.cache_dir() == tmp_path / "xdg" / "jaxpt" / "xla"


def test_second_render_comes_from_the_cache(tmp_path):
    """The same tiny render in fresh processes. The first compiles (``compile_from``
    "compiler") and stores the executable; the second loads it from the program cache
    (nothing traced or lowered: jaxpt.integrator.program_cache), says so in ``--json`` and on
    its status line, compiles in less time and writes the same image, bit for bit. A corrupt
    entry is ignored: that render compiles again (bypassing JAX's own cache, whose copy of the
    executable would serialize without its kernels), writes the same image and rewrites the
    entry, which the next render loads and runs."""
    (tmp_path / "box.txt").write_text(box_scene("box.exr", res="8 8", spp=2))
    env = dict(JAXPT_CACHE_DIR=str(tmp_path / "cache"), JAXPT_CPU_DEVICES="1")

    def render(name):
        r = _run("render", "box.txt", "--output", name, "--json", cwd=tmp_path, **env)
        assert r.returncode == 0, r.stderr
        return json.loads(r.stdout), r.stderr

    (first, err1), (second, err2) = render("a.exr"), render("b.exr")
    assert first["compile_cached"] is False and second["compile_cached"] is True, (first, second)
    assert first["compile_from"] == "compiler" and second["compile_from"] == "program cache"
    assert first["compilation_cache"] == str(tmp_path / "cache")
    assert second["compile_seconds"] < first["compile_seconds"]
    # Loading takes 0.3 s on the 2-core test machine (docs/PERF.md); this only catches a
    # hit that traces or compiles after all, even on a loaded machine.
    assert second["compile_seconds"] < 5.0, second
    assert "compiling the render program (8x8, depth 3) ..." in err1 and "(cached)" not in err1
    assert "(cached)" in err2
    (entry,) = (tmp_path / "cache" / cli.PROGRAMS_SUBDIR).glob("pass_step-*.bin")
    a = read_image(tmp_path / "a.exr")
    np.testing.assert_array_equal(a, read_image(tmp_path / "b.exr"))

    data = bytearray(entry.read_bytes())
    data[len(data) // 2] ^= 0xFF  # one corrupt byte
    entry.write_bytes(bytes(data))
    third, err3 = render("c.exr")
    assert third["compile_from"] == "compiler" and third["compile_cached"] is False, third
    assert "ignoring" in err3 and "corrupt" in err3
    np.testing.assert_array_equal(a, read_image(tmp_path / "c.exr"))
    assert entry.read_bytes() != bytes(data)  # rewritten
    fourth, _ = render("d.exr")
    assert fourth["compile_from"] == "program cache", fourth
    np.testing.assert_array_equal(a, read_image(tmp_path / "d.exr"))


def test_multi_device_render_comes_from_the_cache(tmp_path):
    """The sharded pass (the CLI's default on a multi-core CPU) is cached the same way: the
    second render loads it and writes the same image."""
    (tmp_path / "box.txt").write_text(box_scene("box.exr", res="8 8", spp=2))
    env = dict(JAXPT_CACHE_DIR=str(tmp_path / "cache"), JAXPT_CPU_DEVICES="2")
    reps = []
    for name in ("a.exr", "b.exr"):
        r = _run("render", "box.txt", "--output", name, "--json", "--devices", "2", cwd=tmp_path, **env)
        assert r.returncode == 0, r.stderr
        reps.append(json.loads(r.stdout))
    assert [r["devices"] for r in reps] == [2, 2]
    assert [r["compile_from"] for r in reps] == ["compiler", "program cache"], reps
    assert len(list((tmp_path / "cache" / cli.PROGRAMS_SUBDIR).glob("sharded_pass-*.bin"))) == 1
    np.testing.assert_array_equal(read_image(tmp_path / "a.exr"), read_image(tmp_path / "b.exr"))


class _DroppingSession(_FakeSession):
    """Two passes, no Ctrl-C, three non-finite samples dropped."""

    def passes(self):
        while self.spp_done < self.spp:
            self.spp_done += 1
            self.render_seconds += 0.25
            self.nonfinite_samples += 3 if self.spp_done == 1 else 0
            yield SimpleNamespace(spp_done=self.spp_done)


def test_status_and_summary_lines(tmp_path, monkeypatch, capsys):
    (tmp_path / "box.txt").write_text(box_scene("box.exr", spp=2))
    monkeypatch.chdir(tmp_path)
    monkeypatch.setenv("JAXPT_CACHE_DIR", "off")
    monkeypatch.setattr(cli, "RenderSession", _DroppingSession)
    assert cli.main(["render", "box.txt"]) == 0
    cap = capsys.readouterr()
    assert cap.err.splitlines()[0] == "jaxpt: compiling the render program (16x16, depth 3) ..."
    assert cap.err.splitlines()[1].startswith("jaxpt: compiled in ")
    line = cap.out.strip()
    assert line.startswith("wrote box.exr (16x16, 2 spp") and ": compile 0.00 s, " in line
    assert "render 0.50 s" in line and line.endswith("; 3 non-finite samples dropped)")
    assert cli.main(["render", "box.txt", "--quiet"]) == 0
    cap = capsys.readouterr()
    assert cap.out == "" and cap.err == ""
    # --depth 0 renders only black: said in one warning line, even with --quiet.
    assert cli.main(["render", "box.txt", "--quiet", "--depth", "0"]) == 0
    assert _one_line(capsys.readouterr().err, "warning: --depth 0").endswith("the image is black")


def _one_line(err: str, needle: str) -> str:
    lines = [ln for ln in err.splitlines() if ln.strip()]
    assert len(lines) == 1, err
    assert needle in lines[0] and "Traceback" not in err, err
    return lines[0]


def test_output_that_cannot_be_written_fails_before_rendering(tmp_path, monkeypatch, capsys):
    """An output under a file, or in a directory where nothing can be created, is an environment
    error (exit 3) named in one line before anything renders; a missing directory is still
    created (as before)."""
    (tmp_path / "box.txt").write_text(box_scene("box.png", spp=2))
    (tmp_path / "plain").write_text("a file, not a directory")
    r = _run("render", "box.txt", "--output", "plain/sub/x.png", cwd=tmp_path, timeout=120,
             JAXPT_CACHE_DIR="off")
    assert r.returncode == 3, r.stderr
    line = _one_line(r.stderr, "plain/sub/x.png")
    assert "not a directory" in line and "compiling" not in r.stderr
    assert sorted(p.name for p in tmp_path.iterdir()) == ["box.txt", "plain"]

    monkeypatch.chdir(tmp_path)
    monkeypatch.setenv("JAXPT_CACHE_DIR", "off")
    monkeypatch.setattr(cli, "RenderSession", _DroppingSession)
    for out in ("/proc/jaxpt-out.png", "/sys/jaxpt-out.png"):
        if cli.unwritable_reason(out) is None:
            continue  # a machine where it can be written after all
        assert cli.main(["render", "box.txt", "--output", out]) == 3
        line = _one_line(capsys.readouterr().err, out)
        assert "cannot write the output" in line
    assert "3 environment error" in cli.EPILOG
    assert cli.main(["render", "box.txt", "--output", "new/dir/x.exr", "--quiet"]) == 0
    assert (tmp_path / "new" / "dir" / "x.exr").is_file()


def test_missing_image_writer_fails_before_rendering(tmp_path, monkeypatch, capsys):
    """A PNG output whose writer (colour-science) does not import is named in one line with
    exit 3 before anything renders, not after the render as an unexpected error."""
    import jaxpt.io.image as image

    (tmp_path / "box.txt").write_text(box_scene("box.png", spp=2))
    monkeypatch.chdir(tmp_path)
    monkeypatch.setenv("JAXPT_CACHE_DIR", "off")

    def rendering(*a, **k):
        raise AssertionError("rendered although the output cannot be written")

    def no_colour():
        raise ModuleNotFoundError("No module named 'colour'")

    monkeypatch.setattr(cli, "RenderSession", rendering)
    monkeypatch.setattr(image, "import_colour", no_colour)
    assert cli.main(["render", "box.txt", "--quiet"]) == 3
    line = _one_line(capsys.readouterr().err, "box.png")
    assert "writer" in line and "colour" in line
    assert sorted(p.name for p in tmp_path.iterdir()) == ["box.txt"]


def test_environment_errors_after_rendering(tmp_path, monkeypatch, capsys):
    """A full disk at the final write: the image goes to the temporary directory instead and the
    one-line message says where (exit 3). Out of memory: exit 3 with a one-line message, not
    'unexpected'."""
    (tmp_path / "box.txt").write_text(box_scene("box.exr", spp=2))
    monkeypatch.chdir(tmp_path)
    monkeypatch.setenv("JAXPT_CACHE_DIR", "off")
    monkeypatch.setattr(cli, "RenderSession", _DroppingSession)
    real_write = cli.write_image

    def full_disk(path, img):
        if Path(path).parent == Path(tempfile.gettempdir()):
            return real_write(path, img)
        raise OSError(errno.ENOSPC, os.strerror(errno.ENOSPC), str(path))

    monkeypatch.setattr(cli, "write_image", full_disk)
    assert cli.main(["render", "box.txt", "--quiet"]) == 3
    line = _one_line(capsys.readouterr().err, "no space left")
    saved = Path(line.split("written to ")[1].split("'")[1])
    try:
        assert saved.parent == Path(tempfile.gettempdir()) and "box.exr" in saved.name
        assert np.allclose(read_image(saved), 0.5)  # the fake session's image after 2 spp
    finally:
        saved.unlink(missing_ok=True)
    monkeypatch.setattr(cli, "write_image", real_write)

    def no_memory(self):
        raise MemoryError()

    monkeypatch.setattr(_DroppingSession, "compile", no_memory)
    assert cli.main(["render", "box.txt", "--quiet"]) == 3
    line = _one_line(capsys.readouterr().err, "out of memory")
    assert "unexpected" not in line
    monkeypatch.undo()


def test_huge_resolution_fails_fast(tmp_path, monkeypatch, capsys):
    """``--resolution 100000x100000`` is refused from a memory estimate before anything is
    compiled or allocated, with the size it needs (exit 3)."""
    (tmp_path / "box.txt").write_text(box_scene("box.png", spp=2))
    monkeypatch.chdir(tmp_path)
    monkeypatch.setenv("JAXPT_CACHE_DIR", "off")
    t0 = time.perf_counter()
    assert cli.main(["render", "box.txt", "--resolution", "100000x100000"]) == 3
    assert time.perf_counter() - t0 < 10
    line = _one_line(capsys.readouterr().err, "100000x100000")
    assert "GiB" in line and "--resolution" in line
    assert cli.film_bytes(100000, 100000) >= 10**10 * 12 * 8  # 1e10 pixels, 8 float32 RGB buffers
    assert sorted(p.name for p in tmp_path.iterdir()) == ["box.txt"]


def test_early_ctrl_c_in_main(monkeypatch, capsys):
    """Ctrl-C while the arguments are parsed (the first thing main does): one line, exit 130."""
    def interrupted():
        raise KeyboardInterrupt

    monkeypatch.setattr(cli, "_parser", interrupted)
    assert cli.main(["render", "x.txt"]) == 130
    assert capsys.readouterr().err == "jaxpt: interrupted\n"


def test_huge_spp_plans_at_once_and_ctrl_c_writes_the_passes_done(tmp_path):
    """``--spp 2000000000`` at 16x16: the render starts compiling about as soon as JAX is up (no
    plan of every pass), and a Ctrl-C once passes have run stops it with exit 130, one line that
    says so, and the image of the passes done. A Ctrl-C during compilation writes nothing: it is
    sent the moment the first run says "compiling", and that run compiles cold (seconds), so the
    signal always lands before the first pass; the second run then finds the program cached."""
    (tmp_path / "box.txt").write_text(box_scene("box.exr", spp=1))
    args = [sys.executable, "-m", "jaxpt", "render", "box.txt", "--spp", "2000000000", "--depth", "1",
            "--spp-per-pass", "1", "--json"]
    for stop_after, out in (("compiling", "early.exr"), ("compiled in", "late.exr")):
        t0 = time.perf_counter()
        p = subprocess.Popen([*args, "--output", out], cwd=tmp_path,
                             env=_env(JAXPT_CPU_DEVICES="1", JAXPT_CACHE_DIR=str(tmp_path / "cache")),
                             stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
        try:
            lines = []
            while True:
                ln = p.stderr.readline()
                assert ln, "".join(lines)
                lines.append(ln)
                if "compiling" in ln:
                    t_plan = time.perf_counter() - t0
                if stop_after in ln:
                    break
            if stop_after == "compiled in":
                time.sleep(1.0)
            p.send_signal(signal.SIGINT)
            stdout, rest = p.communicate(timeout=120)
        finally:
            if p.poll() is None:
                p.kill()
        assert t_plan < 30, t_plan  # JAX's start-up and the scene: no list of ~5e9 passes
        assert p.returncode == 130, (lines, rest)
        if stop_after == "compiled in":
            line = _one_line(rest, "interrupted: wrote")
            assert "of 2000000000 spp" in line
            rep = json.loads(stdout)
            assert rep["interrupted"] is True and 0 < rep["spp"] < 2000000000
            assert rep["compile_cached"] is True and rep["spp_requested"] == 2000000000
            assert read_image(tmp_path / out).shape == (16, 16, 3)
        else:  # the compilation finishes, then no pass runs
            said = [ln for ln in rest.splitlines() if "interrupted" in ln]
            assert said == ["jaxpt: interrupted before the first pass finished; nothing written"], rest
            assert "Traceback" not in rest and not (tmp_path / out).exists()


def test_grad_errors_speak_in_flags(tmp_path, monkeypatch, capsys):
    """The library's keyword names in a rejected ``jaxpt grad`` become the CLI's flags."""
    (tmp_path / "box.txt").write_text(box_scene("box.exr", res="8 8", spp=1))
    monkeypatch.chdir(tmp_path)
    monkeypatch.setenv("JAXPT_CACHE_DIR", "off")
    assert cli.main(["grad", "box.txt", "--wrt", "fovy", "--filter", "box"]) == 2
    err = capsys.readouterr().err
    assert "--filter tent" in err and "--gradient naive" in err, err
    assert "filter=" not in err and "gradient=" not in err
    assert sorted(p.name for p in tmp_path.iterdir()) == ["box.txt"]
    assert cli._cli_spelling("use method='naive' or spp=4 with focus_distance") == \
        "use --gradient naive or --spp 4 with focus_distance"


def test_check_without_a_scene_says_what_it_runs(capsys):
    """``jaxpt check`` without SCENE runs the stability battery, not the bundled scene: its help
    says so, and so does its first line (here with no case selected, so nothing renders)."""
    from jaxpt.tools import check

    with pytest.raises(SystemExit):
        check.main(["--help"])
    out = capsys.readouterr().out
    assert "whole battery" in out and "cornell.txt" in out and "Exit status" in out
    assert cli.main(["check", "--quick", "--case", "no-such-case"]) == 0
    err = capsys.readouterr().err
    assert err.startswith("jaxpt check: the quick stability battery: 0 cases (give a SCENE")


def test_worker_plans_do_not_grow_with_spp():
    """``--workers``: each worker's share of the passes is made as it is iterated, the same
    sub-passes as jaxpt.parallel.distributed.plan, and costs nothing to build or send for 5e9 spp."""
    import pickle

    from jaxpt.parallel import distributed
    from jaxpt.parallel.workers import _SubPasses

    for spp, k, n in ((1, 1, 2), (7, 2, 2), (16, 4, 3), (100, 7, 4)):
        full = distributed.plan(spp, k, n)
        for w in range(n):
            assert list(_SubPasses(w, n, spp, k)) == [entries[w] for entries in full], (spp, k, n, w)
    t0 = time.perf_counter()
    huge = _SubPasses(1, 2, 5_000_000_000, 256)
    first = [next(iter(huge)) for _ in range(1)]
    assert first == [(1, 256)] and len(pickle.dumps(huge)) < 200
    assert time.perf_counter() - t0 < 0.1


def test_spp_beyond_the_sample_index_is_refused_before_anything_runs(tmp_path):
    """More samples per pixel than a 32-bit sample index holds: a usage error (exit 2) naming
    the limit, before JAX starts; and from the library, a ValueError with the same words
    (``jaxpt.options.check_spp``)."""
    (tmp_path / "box.txt").write_text(box_scene("box.exr", spp=1))
    r = subprocess.run([sys.executable, "-m", "jaxpt", "render", "box.txt", "--spp", "2147483648"],
                       cwd=tmp_path, env=_env(), capture_output=True, text=True, timeout=120)
    limit = "spp must be an integer in [1, 2147483647] (a pixel's sample index is a 32-bit integer)"
    assert r.returncode == 2 and f"argument --spp: {limit}, found 2147483648" in r.stderr, r.stderr
    assert not (tmp_path / "box.exr").exists()
    from jaxpt.build import build_scene
    from jaxpt.io.scene_file import parse_scene
    from jaxpt.render import RenderSession

    with pytest.raises(ValueError, match=re.escape(f"{limit}, found 2147483648")):
        RenderSession(build_scene(parse_scene(box_scene("box.exr", spp=1))), spp=2**31)
