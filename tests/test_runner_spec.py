"""pipeline.yaml validation: one clear message per problem, all at once, exit code 2."""

import textwrap

import pytest
import yaml

from runner.cli import main
from runner.spec import SpecError, _check_signature, load_pipeline
from runner.types import Output, StageDef
from tests.toy_stages import PIPELINE, REGISTRY

REG = ["--registry", "tests.toy_stages:REGISTRY"]


def _run_cli(tmp_path, capsys, text, *extra):
    path = tmp_path / "pipeline.yaml"
    path.write_text(text)
    code = main(["run", str(path), *REG, "--cache", str(tmp_path / "c"), "--out", str(tmp_path / "o"), *extra])
    return code, capsys.readouterr().err


def _edit(fn):
    doc = yaml.safe_load(PIPELINE)
    fn(doc)
    return yaml.safe_dump(doc)


CASES = [
    ("unknown stage", lambda d: d["stages"].update(bogus={}), "stages.bogus: unknown stage 'bogus'"),
    ("python name", lambda d: d["stages"].update(x={"stage": "os.system"}), "unknown stage 'os.system'"),
    ("cycle", lambda d: d["stages"]["double"]["inputs"].update(depth="total.summary"),
     "a cycle: accum -> total -> double -> accum"),
    ("no producer", lambda d: d["stages"]["total"]["inputs"].update(meta="nothing.meta"),
     "stages.total.inputs.meta: no stage produces nothing.meta"),
    ("no such port", lambda d: d["stages"]["total"]["inputs"].update(meta="source.nope"),
     "no stage produces source.nope"),
    ("wrong type", lambda d: d["stages"]["double"]["params"].update(scale="2"),
     "stages.double.params.scale: expected float, got '2' (str)"),
    ("unknown param", lambda d: d["stages"]["double"]["params"].update(scael=2.0),
     "stages.double.params: unknown parameter 'scael'"),
    ("missing file", lambda d: d["source"].update(params={"calibration": "no/such.json"}),
     "source.params.calibration: file not found"),
    ("unknown key", lambda d: d["stages"]["double"].update(module="x.y"), "stages.double: unknown key 'module'"),
    ("unknown top key", lambda d: d.update(python="import os"), "pipeline.yaml: unknown key 'python'"),
    ("unwired port", lambda d: d["stages"]["accum"]["inputs"].pop("prev"), "input port 'prev' is not wired"),
    ("prev into a sequence stage", lambda d: d["stages"]["total"]["inputs"].update(states="accum.state@prev"),
     "'@prev' needs a frame or chain consumer"),
    ("own prev on frame stage", lambda d: d["stages"]["frame_mesh"]["inputs"].update(shape="frame_mesh.mesh@prev"),
     "a stage that reads its own previous result must have scope chain"),
    ("head into a sequence stage", lambda d: d["stages"]["total"]["inputs"].update(states="accum.state@head:2"),
     "stages.total.inputs.states: '@head:2' needs a frame or chain consumer"),
    ("head of a sequence value", lambda d: d["stages"]["frame_mesh"]["inputs"].update(x="source.meta@head:2"),
     "'@head:2' needs a frame or chain consumer and a frame, chain or sequence-fanout producer, got sequence -> frame"),
    ("head of no frames", lambda d: d["stages"]["frame_mesh"]["inputs"].update(x="double.x@head:0"),
     "expected 'stage.port', 'stage.port@prev', 'stage.port@next' or 'stage.port@head:K' (K >= 1), "
     "got 'double.x@head:0'"),
    ("next into a sequence stage", lambda d: d["stages"]["total"]["inputs"].update(states="accum.state@next"),
     "'@next' needs a frame or chain consumer"),
    ("own next on frame stage", lambda d: d["stages"]["frame_mesh"]["inputs"].update(shape="frame_mesh.mesh@next"),
     "a stage that reads its own next result must have scope chain"),
    ("own prev and next", lambda d: d["stages"]["accum"]["inputs"].update(x="accum.state@next"),
     "accum.prev (accum.state@prev) and accum.x (accum.state@next) lie on one loop"),
    ("prev and next on a loop of two", lambda d: (
        d["stages"].update(back={"stage": "accum", "inputs": {"x": "accum.state", "prev": "back.state@prev"}}),
        d["stages"]["accum"]["inputs"].update(x="back.state@next")),
     "accum.prev (accum.state@prev) and accum.x (back.state@next) lie on one loop"),
    ("next export", lambda d: d["exports"].update({"{sequence}/n/{frame}.mcap": "double.x@next"}),
     "no stage produces 'double.x@next'"),
    ("own head is a cycle", lambda d: d["stages"]["accum"]["inputs"].update(x="accum.state@head:2"),
     "a cycle: accum -> accum"),
    ("head export", lambda d: d["exports"].update({"{sequence}/h/{frame}.mcap": "double.x@head:2"}),
     "no stage produces 'double.x@head:2'"),
    ("sequence field on a group fanout-free export", lambda d: d["exports"].update({"{sequence}/{frame}.ply": "subject_shape.mesh"}),
     "a group output needs exactly the fields ['group']"),
    ("bad export", lambda d: d["exports"].update({"{sequence}/a.mcap": "double.x"}),
     "needs exactly the fields ['frame', 'sequence']"),
    ("group_by missing", lambda d: d["stages"]["subject_shape"].pop("group_by"), "group_by is required"),
    ("params_from nothing", lambda d: d["stages"]["accum"].update(params_from="ghost"),
     "stages.accum.params_from: must name another entry under stages:, got 'ghost'"),
    ("params_from itself", lambda d: d["stages"]["accum"].update(params_from="accum"),
     "stages.accum.params_from: must name another entry under stages:, got 'accum'"),
    ("params_from a taker", lambda d: (d["stages"]["accum"].update(params_from="double"),
                                       d["stages"]["total"].update(params_from="accum")),
     "stages.total.params_from: 'accum' takes its own parameters from 'double'; name the entry that holds them"),
]


@pytest.mark.parametrize("name,edit,message", CASES, ids=[c[0] for c in CASES])
def test_bad_pipeline_exits_2_with_message(tmp_path, capsys, name, edit, message):
    code, err = _run_cli(tmp_path, capsys, _edit(edit))
    assert code == 2
    assert message in err
    assert not (tmp_path / "c").exists()  # nothing ran


def test_all_problems_reported_at_once(tmp_path, capsys):
    def many(d):
        d["stages"]["double"]["params"].update(scale="x", nope=1)
        d["stages"]["total"]["inputs"].update(meta="ghost.meta")
        d["stages"].update(bogus={})
    code, err = _run_cli(tmp_path, capsys, _edit(many))
    assert code == 2
    assert "cannot run: 4 problem(s) with pipeline.yaml or the command line:" in err
    for part in ("expected float", "unknown parameter 'nope'", "no stage produces ghost.meta", "unknown stage 'bogus'"):
        assert part in err


def test_missing_input_folder_and_bad_frames(tmp_path, capsys):
    code, err = _run_cli(tmp_path, capsys, PIPELINE, "--input", str(tmp_path / "absent"))
    assert code == 2 and f"--input {tmp_path / 'absent'}: file not found" in err
    code, err = _run_cli(tmp_path, capsys, PIPELINE, "--frames", "3")
    assert code == 2 and "--frames must be START:STOP" in err


def _entry_points_of(monkeypatch, site):
    """Let ``runner.cli`` see the distributions in ``site`` alone (not, say, this project
    itself when it is installed: ``pip install .``, or the egg-info a wheel build leaves)."""
    import importlib.metadata as md

    monkeypatch.setattr(md, "entry_points", lambda group: md.EntryPoints(
        ep for d in md.distributions(path=[str(site)]) for ep in d.entry_points if ep.group == group))


def test_not_yaml_and_no_registry(tmp_path, capsys, monkeypatch):
    _entry_points_of(monkeypatch, tmp_path / "no_site")
    code, err = _run_cli(tmp_path, capsys, "stages: [unclosed")
    assert code == 2 and "not valid YAML" in err
    monkeypatch.chdir(tmp_path)
    (tmp_path / "pipeline.yaml").write_text(PIPELINE)
    assert main(["run", "pipeline.yaml"]) == 2
    assert "no registry" in capsys.readouterr().err


def test_registry_from_an_installed_package(tmp_path, capsys, monkeypatch):
    """With no pyproject.toml beside pipeline.yaml or in the cwd, the one installed package
    that declares a ``runner.registries`` entry point gives the registry; with two, the
    error names both."""
    from runner.cli import registry_spec
    from tests.test_runner_hashing import _installed

    site = tmp_path / "site"
    _installed(site, "one_dist", ["one"], "[runner.registries]\nfirst = one.registry:REGISTRY\n")
    _entry_points_of(monkeypatch, site)
    root = tmp_path / "here"
    root.mkdir()
    assert registry_spec(root, None) == "one.registry:REGISTRY"
    assert registry_spec(root, "mine:R") == "mine:R"
    _installed(site, "two_dist", ["two"], "[runner.registries]\nsecond = two.registry:REGISTRY\n")
    monkeypatch.chdir(root)
    (root / "pipeline.yaml").write_text(PIPELINE)
    assert main(["run", "pipeline.yaml"]) == 2
    err = capsys.readouterr().err
    assert "no registry" in err and "several (first, second)" in err


def test_init_writes_an_installed_packages_pipeline(tmp_path, capsys, monkeypatch):
    """``init`` copies the pipeline.yaml the one installed package ships (its
    ``runner.pipelines`` entry point) into the working folder, byte for byte; it never
    replaces a file without --force, and says what is wrong when there is no single source."""
    from tests.test_runner_hashing import _installed

    site = tmp_path / "site"
    (site / "onepkg").mkdir(parents=True)
    (site / "onepkg" / "__init__.py").write_text("")
    (site / "onepkg" / "flow.yaml").write_text(PIPELINE)
    _installed(site, "one_dist", ["onepkg"], "[runner.pipelines]\nfirst = onepkg:flow.yaml\n")
    _entry_points_of(monkeypatch, site)
    monkeypatch.syspath_prepend(str(site))
    here = tmp_path / "here"
    here.mkdir()
    monkeypatch.chdir(here)
    assert main(["init"]) == 0
    assert (here / "pipeline.yaml").read_text() == PIPELINE
    assert "from onepkg:flow.yaml" in capsys.readouterr().out
    (here / "pipeline.yaml").write_text("edited by the user\n")
    assert main(["init"]) == 2
    assert "exists; --force replaces it" in capsys.readouterr().err
    assert (here / "pipeline.yaml").read_text() == "edited by the user\n"
    assert main(["init", "--force"]) == 0 and (here / "pipeline.yaml").read_text() == PIPELINE
    assert main(["init", "sub/other.yaml"]) == 0 and (here / "sub" / "other.yaml").read_text() == PIPELINE
    assert main(["init", "sub"]) == 2 and "is a folder" in capsys.readouterr().err
    assert main(["init", "x.yaml", "--from", "onepkg:missing.yaml"]) == 2
    assert "cannot read pipeline 'onepkg:missing.yaml'" in capsys.readouterr().err and not (here / "x.yaml").exists()
    for bad in ("no-colon", "", "a:b:c"):
        assert main(["init", "x.yaml", "--from", bad]) == 2
        assert "must be 'package:resource'" in capsys.readouterr().err
    for odd in (".rel:flow.yaml", "json.decoder:x.yaml"):  # a relative name; a module, not a package
        assert main(["init", "x.yaml", "--from", odd]) == 2 and "cannot read pipeline" in capsys.readouterr().err
    (here / "real.yaml").write_text("the user's own\n")
    (here / "link.yaml").symlink_to(here / "real.yaml")
    (here / "dangling.yaml").symlink_to(here / "gone.yaml")
    for link in ("link.yaml", "dangling.yaml"):  # never written through, never replaced
        assert main(["init", link, "--force"]) == 2 and "symbolic link" in capsys.readouterr().err
    assert (here / "real.yaml").read_text() == "the user's own\n" and (here / "link.yaml").is_symlink()
    assert not (here / "gone.yaml").exists()
    # two packages under one entry point name are two sources, not one
    _installed(site, "two_dist", ["twopkg"], "[runner.pipelines]\nfirst = twopkg:p.yaml\n")
    assert main(["init", "y.yaml"]) == 2
    err = capsys.readouterr().err
    assert "several (first, first)" in err and "--from onepkg:flow.yaml or twopkg:p.yaml" in err and not (
        here / "y.yaml").exists()
    _entry_points_of(monkeypatch, tmp_path / "no_site")
    assert main(["init", "y.yaml"]) == 2 and "no installed package ships one" in capsys.readouterr().err


def test_signature_checked_against_declared_inputs():
    def fn(params, *, a, c):
        return {}
    sd = StageDef(name="s", fn=fn, scope="frame", inputs=("a", "b"), outputs={"o": Output("json")})
    problems = []
    _check_signature(sd, "stages.s", problems)
    assert any("no keyword for declared input 'b'" in p for p in problems)
    assert any("requires keyword 'c'" in p for p in problems)


def test_valid_pipeline_loads_into_frozen_dataclasses(tmp_path):
    path = tmp_path / "pipeline.yaml"
    path.write_text(PIPELINE)
    p = load_pipeline(path, REGISTRY)
    assert p.order[0] in ("source", "const") and p.order.index("double") < p.order.index("accum")
    assert [s.name for s in p.sequences] == ["alpha", "beta", "gamma"]
    assert p.nodes["double"].params.scale == 2.0
    with pytest.raises(Exception):
        p.nodes["double"].params.scale = 3.0
    with pytest.raises(SpecError) as exc:
        load_pipeline(path, REGISTRY, [tmp_path / "a" / "x", tmp_path / "b" / "x"])
    assert len(exc.value.problems) == 2


def test_dag_formats(tmp_path, capsys):
    path = tmp_path / "pipeline.yaml"
    path.write_text(PIPELINE)
    assert main(["dag", str(path), *REG, "--format", "dot"]) == 0
    dot = capsys.readouterr().out
    assert dot.startswith("digraph pipeline {") and '"accum" -> "accum" [label="state->prev", style=dashed]' in dot
    assert main(["dag", str(path), *REG, "--format", "mermaid"]) == 0
    mer = capsys.readouterr().out
    assert mer.startswith("flowchart LR") and "double -->|x->x| accum" in mer and "accum -.->|state->prev| accum" in mer


def test_duplicate_input_names(tmp_path, capsys):
    a = tmp_path / "a" / "seq"
    b = tmp_path / "b" / "seq"
    a.mkdir(parents=True)
    b.mkdir(parents=True)
    code, err = _run_cli(tmp_path, capsys, textwrap.dedent(PIPELINE), "--input", str(a), "--input", str(b))
    assert code == 2 and "sequence name 'seq' appears more than once" in err


@pytest.mark.parametrize("item,message", [
    ("double.scale", "expected NODE.PARAM=VALUE"),
    ("ghost.scale=2", "no stage named 'ghost'"),
    ("double.scael=2", "stages.double.params: unknown parameter 'scael'"),
    ("double.scale=fast", "stages.double.params.scale: expected float, got 'fast' (str)"),
    ("double.scale=[1, 2]", "VALUE must be a single value"),
])
def test_bad_set_overrides_exit_2(tmp_path, capsys, item, message):
    code, err = _run_cli(tmp_path, capsys, PIPELINE, "--set", item)
    assert code == 2 and message in err, err
    assert not (tmp_path / "c").exists()


def test_set_overrides_equal_an_edited_file(tmp_path):
    reg = REGISTRY
    path = tmp_path / "pipeline.yaml"
    path.write_text(PIPELINE)
    over = load_pipeline(path, reg, overrides=["double.scale=3", "subject_shape.offset=0.5"])
    edited = tmp_path / "edited.yaml"
    edited.write_text(_edit(lambda d: (d["stages"]["double"]["params"].update(scale=3.0),
                                       d["stages"]["subject_shape"].update(params={"offset": 0.5}))))
    ref = load_pipeline(edited, reg)
    assert over.nodes["double"].params == ref.nodes["double"].params
    assert over.nodes["subject_shape"].params == ref.nodes["subject_shape"].params
    assert over.nodes["double"].params != load_pipeline(path, reg).nodes["double"].params
    assert yaml.safe_load(path.read_text()) == yaml.safe_load(PIPELINE)  # the file itself is untouched


def test_input_names_directories_by_name_files_by_stem(tmp_path, capsys):
    path = tmp_path / "pipeline.yaml"
    path.write_text(PIPELINE)
    (tmp_path / "walk").mkdir()
    (tmp_path / "rec.mcap").write_bytes(b"")
    (tmp_path / "other").mkdir()
    (tmp_path / "other" / "walk.mcap").write_bytes(b"")
    p = load_pipeline(path, REGISTRY, [tmp_path / "walk", tmp_path / "rec.mcap"])
    assert [s.name for s in p.sequences] == ["walk", "rec"]
    code, err = _run_cli(tmp_path, capsys, PIPELINE, "--input", str(tmp_path / "walk"),
                         "--input", str(tmp_path / "other" / "walk.mcap"))
    assert code == 2 and "sequence name 'walk' appears more than once" in err, err


def test_set_gives_a_text_parameter_its_text(tmp_path):
    """``--set`` reads VALUE as YAML, but a str parameter takes the text as typed: a name
    that looks like a number (``007``) or a boolean (``yes``) stays a name."""
    path = tmp_path / "pipeline.yaml"
    path.write_text(PIPELINE)
    for text in ("007", "yes", "1e3", "alice"):
        p = load_pipeline(path, REGISTRY, overrides=[f"double.only_sequence={text}", "double.scale=3"])
        assert p.nodes["double"].params.only_sequence == text
        assert p.nodes["double"].params.scale == 3.0


def test_params_from_takes_the_other_nodes_parameters(tmp_path):
    """``params_from: double``: accum (the same params class) starts from double's
    parameters, file and ``--set`` alike; its own override them; a stage whose params class
    lacks them (frame_mesh) takes none and is not refused."""
    path = tmp_path / "pipeline.yaml"
    path.write_text(_edit(lambda d: (d["stages"]["double"]["params"].update(scale=3.0, sleep_s=0.25),
                                     d["stages"]["accum"].update(params_from="double", params={"sleep_s": 0.5}),
                                     d["stages"]["frame_mesh"].update(params_from="double"))))
    p = load_pipeline(path, REGISTRY)
    assert p.nodes["accum"].params.scale == 3.0  # double's
    assert p.nodes["accum"].params.sleep_s == 0.5  # its own
    assert p.nodes["frame_mesh"].params.offset == 0.0
    over = load_pipeline(path, REGISTRY, overrides=["double.scale=7", "accum.log=x"])
    assert over.nodes["accum"].params.scale == 7.0 and over.nodes["double"].params.scale == 7.0
    assert over.nodes["accum"].params.log == "x" and over.nodes["double"].params.log == ""
    own = load_pipeline(path, REGISTRY, overrides=["double.scale=7", "accum.scale=5"])
    assert own.nodes["accum"].params.scale == 5.0 and own.nodes["double"].params.scale == 7.0
    (tmp_path / "plain.yaml").write_text(PIPELINE)
    plain = load_pipeline(tmp_path / "plain.yaml", REGISTRY, overrides=["double.scale=7"])
    assert plain.nodes["accum"].params.scale == 2.0  # without params_from, nothing is shared


@pytest.mark.parametrize("extra, fragment", [
    (["--frames", "5:2"], "--frames '5:2' is empty: STOP must be greater than START"),
    (["--frames", "2:2"], "--frames '2:2' is empty"),
    (["--jobs", "0"], "--jobs must be at least 1, got 0"),
])
def test_usage_errors_before_any_work(tmp_path, capsys, extra, fragment):
    code, err = _run_cli(tmp_path, capsys, PIPELINE, *extra)
    assert code == 2 and fragment in err, err
    assert not (tmp_path / "c").exists() or not any((tmp_path / "c").rglob("*.json"))  # nothing ran


def test_out_must_be_a_folder_and_the_cache_writable(tmp_path, capsys):
    (tmp_path / "afile").write_text("x")
    code, err = _run_cli(tmp_path, capsys, PIPELINE, "--out", str(tmp_path / "afile"))
    assert code == 2 and "afile: is a file, not a folder" in err, err
    code, err = _run_cli(tmp_path, capsys, PIPELINE, "--cache", str(tmp_path / "afile" / "cache"))
    assert code == 2 and "not a folder this run can write to" in err, err
