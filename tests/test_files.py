"""Files a command writes or deletes: never an input, never a file it did not create, never half a result."""

import hashlib
import json
import os
import re
import shutil
import zipfile

import numpy as np
import pytest
from conftest import REPO, write_rows
from test_vehicle import _write_citr_clip

from agcnn import onvehicle
from agcnn.cli import main


def _snapshot(root):
    """Every file under ``root`` → SHA-256 of its bytes (links by their target)."""
    return {p.relative_to(root).as_posix(): (str(p.readlink()) if p.is_symlink() else hashlib.sha256(p.read_bytes()).hexdigest())
            for p in sorted(root.rglob("*")) if p.is_symlink() or p.is_file()}


def _error(capsys, command):
    """The one error line on stderr; anything else there must be a one-line warning of the same command."""
    err = capsys.readouterr().err.strip().splitlines()
    errors = [line for line in err if not line.startswith(f"agcnn {command}: warning: ")]
    assert len(errors) == 1 and errors[0].startswith(f"agcnn {command}: error: "), err
    return errors[0]


@pytest.fixture
def scene(tmp_path):
    rows = [(10 * f, p, 0.4 * f, p + 0.01 * f) for f in range(20) for p in (1, 2)]
    return write_rows(tmp_path / "scene.txt", rows)


def _predict(scene, out, *extra):
    return main(["predict", "--input", str(scene), "--start-frame", "0", "--samples", "3", "--out", str(out), *extra])


def test_predict_never_overwrites_its_input(tmp_path, capsys):
    rows = [(10 * f, p, 0.4 * f, p + 0.01 * f) for f in range(20) for p in (1, 2)]
    scene = write_rows(tmp_path / "scene.csv", rows)
    before = scene.read_bytes()
    for extra in ([], ["--force"]):
        assert _predict(scene, tmp_path / "scene", *extra) == 2
        assert "is an input of this command" in _error(capsys, "predict")
        assert scene.read_bytes() == before and not (tmp_path / "scene.json").exists()


def test_predict_refuses_existing_outputs_without_force(tmp_path, scene, capsys):
    assert _predict(scene, tmp_path / "run") == 0
    capsys.readouterr()
    first = (tmp_path / "run.json").read_bytes()
    (tmp_path / "run.json").write_text("mine")
    assert _predict(scene, tmp_path / "run") == 2
    assert "run.csv exists; pass --force" in _error(capsys, "predict")
    assert (tmp_path / "run.json").read_text() == "mine"
    assert _predict(scene, tmp_path / "run", "--force") == 0
    assert (tmp_path / "run.json").read_bytes() == first  # the same seed gives the same forecast


def test_predict_output_names(tmp_path, scene, capsys):
    assert _predict(scene, tmp_path / "results" / "run.v2") == 0  # no with_suffix truncation to run.csv
    assert sorted(p.name for p in (tmp_path / "results").iterdir()) == ["run.v2.csv", "run.v2.json", "run.v2.png"]
    assert _predict(scene, tmp_path / "named.json") == 0  # an output suffix is taken as the prefix's end
    assert (tmp_path / "named.csv").exists() and not (tmp_path / "named.json.csv").exists()
    capsys.readouterr()
    assert _predict(scene, "") == 2
    assert "--out is empty" in _error(capsys, "predict")
    assert _predict(scene, tmp_path / "results") == 2
    assert "is a directory" in _error(capsys, "predict")


def test_predict_refuses_to_write_through_a_symlink(tmp_path, scene, capsys):
    target = tmp_path / "precious.txt"
    target.write_text("keep me")
    (tmp_path / "link.csv").symlink_to(target)
    for extra in ([], ["--force"]):
        assert _predict(scene, tmp_path / "link", *extra) == 2
        assert "is a symbolic link" in _error(capsys, "predict")
    assert target.read_text() == "keep me" and not (tmp_path / "link.json").exists()


def test_predict_writes_all_outputs_or_none(tmp_path, scene, monkeypatch):
    import agcnn.predict

    def broken_plot(*args, **kwargs):
        raise RuntimeError("disk full")

    monkeypatch.setattr(agcnn.predict, "plot_scene", broken_plot)
    assert _predict(scene, tmp_path / "run") == 2
    assert sorted(p.name for p in tmp_path.iterdir()) == ["scene.txt"]  # no CSV/JSON, no temporary file


def _citr(tmp_path, clips=("demo_01",)):
    scenario = tmp_path / "citr" / "scenario"
    scenario.mkdir(parents=True, exist_ok=True)
    for name in clips:
        _write_citr_clip(scenario, name, np.arange(0, 300))
    return tmp_path / "citr"


def _vehicle_view(citr, out):
    return main(["vehicle-view", "--citr", str(citr), "--out", str(out), "--dropout", "0"])


@pytest.mark.parametrize("where", ["equal", "parent", "inside"])
def test_vehicle_view_refuses_an_output_overlapping_an_input(tmp_path, capsys, where):
    citr = _citr(tmp_path)
    out = {"equal": citr, "parent": tmp_path, "inside": citr / "scenario" / "out"}[where]
    before = _snapshot(tmp_path)
    assert _vehicle_view(citr, out) == 2
    assert "overlaps the input" in _error(capsys, "vehicle-view")
    assert _snapshot(tmp_path) == before


def test_vehicle_view_replaces_only_what_it_wrote(tmp_path, capsys):
    citr = _citr(tmp_path, ("demo_01", "demo_02"))
    out = tmp_path / "data"
    (out / "eth_ucy").mkdir(parents=True)
    (out / "eth_ucy" / "a.txt").write_text("a split of mine")
    (out / "notes.txt").write_text("my notes")
    assert _vehicle_view(citr, out) == 0
    manifest = json.loads((out / "citr" / "summary.json").read_text())["files"]
    assert set(manifest) == {p for p in _snapshot(out) if p.startswith(("citr/", "citr-full/"))}
    assert (out / "notes.txt").read_text() == "my notes" and (out / "eth_ucy" / "a.txt").exists()

    for path in (citr / "scenario").glob("demo_02_*"):  # a rebuild drops demo_02: only its files go
        path.unlink()
    assert _vehicle_view(citr, out) == 0
    assert not list(out.glob("*/*/demo_02.txt")) and list(out.glob("citr/*/demo_01.txt"))
    assert (out / "notes.txt").read_text() == "my notes" and (out / "eth_ucy" / "a.txt").exists()
    assert not [p for p in out.iterdir() if p.name.startswith(".")]  # no staging folder left

    (out / "citr-full" / "train" / "mine.txt").write_text("added by hand")  # not in the manifest
    before = _snapshot(out)
    capsys.readouterr()
    assert _vehicle_view(citr, out) == 2
    assert "citr-full/train/mine.txt" in _error(capsys, "vehicle-view")
    assert _snapshot(out) == before


def test_vehicle_view_keeps_a_file_added_while_it_builds(tmp_path, monkeypatch):
    import agcnn.onvehicle

    citr = _citr(tmp_path)
    out = tmp_path / "data"
    assert _vehicle_view(citr, out) == 0
    build = agcnn.onvehicle._build

    def slow_build(*args, **kwargs):  # the user saves a file into the old dataset while the rebuild runs
        (out / "citr" / "my_notes.txt").write_text("mine")
        return build(*args, **kwargs)

    monkeypatch.setattr(agcnn.onvehicle, "_build", slow_build)
    assert _vehicle_view(citr, out) == 2
    assert (out / "citr" / "my_notes.txt").read_text() == "mine"


def test_clip_names_must_be_unique_across_sessions(tmp_path, capsys):
    citr = _citr(tmp_path)
    (citr / "other_session").mkdir()
    _write_citr_clip(citr / "other_session", "demo_01", np.arange(0, 300))  # the same clip name elsewhere
    assert _vehicle_view(citr, tmp_path / "data") == 2
    message = _error(capsys, "vehicle-view")
    assert "clip name 'demo_01' also names" in message and "other_session" in message and "scenario" in message
    assert not (tmp_path / "data").exists() or not list((tmp_path / "data").rglob("*.txt"))


def test_vehicle_view_refuses_a_folder_it_did_not_write(tmp_path, capsys):
    citr = _citr(tmp_path)
    out = tmp_path / "data"
    (out / "citr-full").mkdir(parents=True)
    (out / "citr-full" / "raw.csv").write_text("someone's data")
    assert _vehicle_view(citr, out) == 2
    assert "was not written by agcnn vehicle-view" in _error(capsys, "vehicle-view")
    assert (out / "citr-full" / "raw.csv").read_text() == "someone's data"


def test_an_interrupted_rebuild_keeps_the_previous_dataset(tmp_path, monkeypatch):
    citr = _citr(tmp_path)
    out = tmp_path / "data"
    assert _vehicle_view(citr, out) == 0
    before = _snapshot(out)

    def interrupted(*args, **kwargs):
        raise KeyboardInterrupt

    monkeypatch.setattr(onvehicle, "vehicle_view", interrupted)
    assert _vehicle_view(citr, out) == 130
    assert _snapshot(out) == before


def test_download_never_overwrites_other_contents(tmp_path, capsys):
    archive = tmp_path / "repo.zip"
    with zipfile.ZipFile(archive, "w") as zf:
        zf.writestr("Social-STGCNN-master/datasets/zara1/test/a.txt", "0\t1\t1.0\t2.0\n")
        zf.writestr("Social-STGCNN-master/datasets/zara1/train/b.txt", "0\t1\t1.0\t2.0\n")
    out = tmp_path / "data"
    assert main(["download", "--archive", str(archive), "--out", str(out)]) == 0
    assert main(["download", "--archive", str(archive), "--out", str(out)]) == 0  # same bytes: nothing to do
    (out / "zara1" / "train" / "b.txt").write_text("edited")
    (out / "zara1" / "test" / "a.txt").unlink()
    capsys.readouterr()
    assert main(["download", "--archive", str(archive), "--out", str(out)]) == 2
    assert "b.txt exists with other contents" in _error(capsys, "download")
    assert (out / "zara1" / "train" / "b.txt").read_text() == "edited"
    assert not (out / "zara1" / "test" / "a.txt").exists()  # refused before anything was written


def test_export_refuses_an_existing_file_without_force(tmp_path, capsys):
    out = tmp_path / "model.onnx"
    out.write_text("mine")
    assert main(["export", "--out", str(out)]) == 2
    assert "exists; pass --force" in _error(capsys, "export")
    assert out.read_text() == "mine"


def test_no_command_deletes_or_changes_a_file_it_did_not_create(tmp_path, scene, capsys):
    """A user's folder with data, notes and earlier results; every writing command pointed at it."""
    citr = _citr(tmp_path / "inputs")
    home = tmp_path / "home"
    for rel, text in {"notes.txt": "n", "citr/readme.txt": "r", "eth_ucy/zara1/test/a.txt": "0\t1\t0\t0\n",
                      "pred.csv": "mine", "model.onnx": "mine", "index.json": "{}", "summary.json": "{}"}.items():
        (home / rel).parent.mkdir(parents=True, exist_ok=True)
        (home / rel).write_text(text)
    before, inputs = _snapshot(home), _snapshot(citr)
    commands = [
        ["vehicle-view", "--citr", str(citr), "--out", str(home)],
        ["vehicle-view", "--citr", str(citr), "--out", str(citr)],
        ["predict", "--input", str(scene), "--samples", "2", "--out", str(home / "pred")],
        ["export", "--out", str(home / "model.onnx")],
        ["simulate-log", "--citr", str(citr), "--out", str(home), "--force"],  # index.json is no proof it wrote home
        ["evaluate", "--json", str(home / "pred.csv")],
    ]
    for argv in commands:
        assert main(argv) == 2, argv
        capsys.readouterr()
    assert _snapshot(home) == before and _snapshot(citr) == inputs


def test_download_extracts_the_official_weights_but_no_pickles(tmp_path):
    archive = tmp_path / "repo.zip"
    with zipfile.ZipFile(archive, "w") as zf:
        zf.writestr("Social-STGCNN-master/datasets/zara1/test/a.txt", "0\t1\t1.0\t2.0\n")
        for split in ("eth", "zara1"):
            zf.writestr(f"Social-STGCNN-master/checkpoint/social-stgcnn-{split}/val_best.pth", f"weights {split}")
            zf.writestr(f"Social-STGCNN-master/checkpoint/social-stgcnn-{split}/args.pkl", "a pickle")
        zf.writestr("Social-STGCNN-master/checkpoint/social-stgcnn-../val_best.pth", "outside")
    anchors = tmp_path / "anchors"
    assert main(["download", "--archive", str(archive), "--out", str(tmp_path / "data"), "--anchors", str(anchors)]) == 0
    assert _snapshot(anchors).keys() == {"eth/val_best.pth", "zara1/val_best.pth"}
    assert (anchors / "zara1" / "val_best.pth").read_text() == "weights zara1"


def test_atomic_folder_replaces_only_its_own_earlier_output(tmp_path):
    from agcnn.files import MANIFEST, OutputError, atomic_folder

    foreign = tmp_path / "notes"  # a user's folder, even one that holds the file names agcnn writes
    foreign.mkdir()
    for name in ("mine.txt", "index.json", "summary.json"):
        (foreign / name).write_text("keep me")
    with pytest.raises(OutputError, match=f"has no {MANIFEST} of an earlier `agcnn label` run"):
        with atomic_folder(foreign, "label"):
            pass
    assert all((foreign / name).read_text() == "keep me" for name in ("mine.txt", "index.json", "summary.json"))
    out = tmp_path / "out"
    with atomic_folder(out, "label") as folder:
        (folder / "tracks").mkdir()
        (folder / "tracks" / "a.csv").write_text("1")
        (folder / "summary.json").write_text("{}")
    assert json.loads((out / MANIFEST).read_text()) == {"written_by": "agcnn label",
                                                        "paths": ["summary.json", "tracks", "tracks/a.csv"]}
    with atomic_folder(out, "label") as folder:  # an earlier run's output: replaced whole
        (folder / "summary.json").write_text("{}")
    assert sorted(p.name for p in out.iterdir()) == [MANIFEST, "summary.json"]
    (out / "added.txt").write_text("the user's")  # a file added to it since: the folder is no longer ours alone
    with pytest.raises(OutputError, match=re.escape("holds files `agcnn label` did not write (added.txt)")):
        with atomic_folder(out, "label"):
            pass
    assert (out / "added.txt").read_text() == "the user's"
    (out / "added.txt").unlink()
    with pytest.raises(OutputError, match="written by `agcnn label`, not `agcnn simulate-log`"):
        with atomic_folder(out, "simulate-log"):
            pass
    with pytest.raises(RuntimeError), atomic_folder(out, "label") as folder:  # a failed run leaves it as it was
        (folder / "half.txt").write_text("x")
        raise RuntimeError("interrupted")
    assert sorted(p.name for p in out.iterdir()) == [MANIFEST, "summary.json"]
    with pytest.raises(OutputError, match=re.escape("did not write (late.txt)")):
        with atomic_folder(out, "label") as folder:
            (out / "late.txt").write_text("written while the command ran")  # checked again before the swap
    assert (out / "late.txt").is_file()
    (out / "late.txt").unlink()
    link = tmp_path / "link"
    link.symlink_to(out)
    with pytest.raises(OutputError, match="not a folder this command wrote"):
        with atomic_folder(link, "label"):
            pass
    assert [p.name for p in tmp_path.iterdir() if p.name.startswith(".")] == []


def test_output_folder_checks_before_any_work(tmp_path):
    """label and simulate-log refuse, up front, an output that overlaps an input either way, one that exists
    without --force, and with --force one that is not their own earlier output."""
    from agcnn.files import MANIFEST, OutputError, check_output_folder

    source = tmp_path / "logs"
    (source / "bag").mkdir(parents=True)
    for out in (source, source / "labels", tmp_path):  # the input itself, inside it, around it
        with pytest.raises(OutputError, match=re.escape(f"--out {out} overlaps the input {source}")):
            check_output_folder(out, [source], True, "label")
    out = tmp_path / "out"
    check_output_folder(out, [source], False, "label")  # a new folder: nothing to refuse
    out.mkdir()
    with pytest.raises(OutputError, match="exists; pass --force to replace it"):
        check_output_folder(out, [source], False, "label")
    with pytest.raises(OutputError, match=f"has no {MANIFEST}"):
        check_output_folder(out, [source], True, "label")
    (out / MANIFEST).write_text(json.dumps({"written_by": "agcnn label", "paths": []}))
    check_output_folder(out, [source], True, "label")  # its own earlier output, with --force
    with pytest.raises(OutputError, match="not `agcnn simulate-log`"):
        check_output_folder(out, [source], True, "simulate-log")


def test_results_files_replace_earlier_results_only(tmp_path, capsys):
    """--json (and the plot beside --scaling) replaces an earlier result, never another kind of file; checked before
    any work starts."""
    from agcnn.files import OutputError, check_result_file

    notes, plot_json = tmp_path / "notes.txt", tmp_path / "scaling.json"
    notes.write_text("mine")
    (tmp_path / "scaling.png").write_text("not a plot")
    before = _snapshot(tmp_path)
    for argv, says in [(["evaluate", "--json", str(notes)], "notes.txt exists and is not a JSON file"),
                       (["experiment", "velocity-window", "--json", str(notes)], "notes.txt exists and is not a JSON"),
                       (["benchmark", "--sparse-accuracy", str(notes)], "notes.txt exists and is not a JSON"),
                       (["benchmark", "--scaling", str(plot_json)], "scaling.png exists and is not a PNG file"),
                       (["evaluate", "--json", str(tmp_path)], "is a directory")]:
        assert main(argv) == 2, argv
        assert says in _error(capsys, argv[0]), argv
    assert _snapshot(tmp_path) == before
    (tmp_path / "earlier.json").write_text('{"ade": 1}')
    check_result_file(tmp_path / "earlier.json")  # an earlier result: may be replaced
    check_result_file(tmp_path / "new.json")
    (tmp_path / "link.json").symlink_to(tmp_path / "earlier.json")
    with pytest.raises(OutputError, match="symbolic link"):
        check_result_file(tmp_path / "link.json")


def test_ship_to_replaces_only_an_earlier_model(tmp_path, data_root, capsys):
    """``train --ship-to`` refuses a link or a file that is not a checkpoint at the model's name, before training."""
    ship, victim = tmp_path / "ship", tmp_path / "victim.pt"
    ship.mkdir()
    victim.write_text("precious")
    target = ship / "zara1-probabilistic.pt"
    argv = ["train", "--data", str(data_root), "--splits", "eth,zara1", "--epochs", "1", "--limit-scenes", "8",
            "--out", str(tmp_path / "runs"), "--ship-to", str(ship)]  # zara1's target checked before eth trains
    target.symlink_to(victim)
    assert main(argv) == 2
    assert "is a symbolic link; refusing to install a model through it" in _error(capsys, "train")
    target.unlink()
    target.write_text("my notes, named like a model")
    assert main(argv) == 2
    assert "exists and is not an agcnn checkpoint" in _error(capsys, "train")
    assert victim.read_text() == "precious" and target.read_text() == "my notes, named like a model"
    assert not (tmp_path / "runs").exists()  # refused before any training
    notes = tmp_path / "notes.txt"  # --ship-to naming a file: before, refused only after training, as [Errno 17]
    notes.write_text("not a folder")
    assert main([*argv[:-1], str(notes)]) == 2
    assert f"--ship-to {notes}: {notes} is a file, not a folder" in _error(capsys, "train")
    assert main([*argv[:-1], str(notes / "models")]) == 2  # a folder below a file: before, found after training
    assert f"{notes} is a file, not a folder" in _error(capsys, "train")
    assert main([*argv, "--ship"]) == 2
    assert "give --ship (the package's pretrained models) or --ship-to DIR, not both" in _error(capsys, "train")
    assert not (tmp_path / "runs").exists() and notes.read_text() == "not a folder"




def test_a_replaced_file_keeps_its_permissions(tmp_path):
    """--in-place rewrites and other replacements keep a private file private; new files follow the umask."""
    from agcnn.files import write_text_atomic

    private = tmp_path / "private.json"
    private.write_text("{}")
    private.chmod(0o600)
    write_text_atomic(private, "{\"new\": 1}")
    assert private.stat().st_mode & 0o777 == 0o600 and json.loads(private.read_text()) == {"new": 1}
    mask = os.umask(0o022)
    try:
        write_text_atomic(tmp_path / "new.json", "{}")
    finally:
        os.umask(mask)
    assert (tmp_path / "new.json").stat().st_mode & 0o777 == 0o644


def test_the_run_lock_never_writes_through_a_link(tmp_path):
    from agcnn.files import OutputError, run_lock

    notes = tmp_path / "notes.txt"
    notes.write_text("precious notes")
    for name, make in (("soft", lambda lock: lock.symlink_to(notes)), ("hard", lambda lock: os.link(notes, lock))):
        run = tmp_path / name
        run.mkdir()
        make(run / "train.lock")
        with pytest.raises(OutputError, match=r"train.lock is (a symbolic link|not agcnn's lock file)"):
            with run_lock(run):
                pass
        assert notes.read_text() == "precious notes"  # before: replaced by the locking process's id and host
    with run_lock(tmp_path / "fresh"):  # the usual case: a plain file of its own, removed on release
        assert (tmp_path / "fresh" / "train.lock").read_text().startswith(str(os.getpid()))
    assert not (tmp_path / "fresh").exists()


def test_outputs_never_land_inside_an_input_or_on_each_other(tmp_path):
    from agcnn.files import OutputError, check_outputs

    log = tmp_path / "logs" / "log1"
    (log / "bag").mkdir(parents=True)
    (log / "bag" / "metadata.yaml").write_text("rosbag2_bagfile_information: {}")
    with pytest.raises(OutputError, match=r"metadata\.yaml lies inside the input .*log1"):  # before: replaced by weights
        check_outputs([log / "bag" / "metadata.yaml"], [log], force=True)
    with pytest.raises(OutputError, match=r"c\.pt is also this command's"):  # two outputs, one path
        check_outputs([tmp_path / "out" / "c.pt", tmp_path / "out" / ".." / "out" / "c.pt"], [log])
    check_outputs([tmp_path / "out" / "c.pt"], [log])  # beside the input: fine


def test_report_writes_its_readme_and_plots_atomically_and_never_through_links(tmp_path):
    import shutil

    from agcnn.files import OutputError
    from agcnn.report import update_readme

    results = tmp_path / "results"
    results.mkdir()
    for name in ("on_vehicle.json", "eth_ucy.json"):
        shutil.copy(REPO / "results" / name, results)
    readme = tmp_path / "README.md"
    shutil.copy(REPO / "README.md", readme)
    photo = tmp_path / "photo.png"
    photo.write_bytes(b"\x89PNG\r\n\x1a\nmy holiday")
    os.link(photo, results / "on_vehicle.png")  # a hard link: the plot replaces the name, not the photo
    update_readme(readme, results)
    assert photo.read_bytes() == b"\x89PNG\r\n\x1a\nmy holiday" and (results / "on_vehicle.png").stat().st_size > 10_000
    (results / "eth_ucy_calibration.png").unlink()
    (results / "eth_ucy_calibration.png").symlink_to(photo)
    with pytest.raises(OutputError, match=r"eth_ucy_calibration\.png is a symbolic link"):
        update_readme(readme, results)
    assert photo.read_bytes() == b"\x89PNG\r\n\x1a\nmy holiday"  # before: overwritten by the plot
    (results / "eth_ucy_calibration.png").unlink()
    link = tmp_path / "LINK.md"
    link.symlink_to(readme)
    with pytest.raises(OutputError, match=r"LINK\.md is a symbolic link"):
        update_readme(link, results)


def test_a_run_folder_that_is_a_link_or_holds_the_users_files_is_refused_before_training(tmp_path, data_root):
    from agcnn.files import OutputError
    from agcnn.pipeline import train_and_ship

    precious = tmp_path / "precious"
    precious.mkdir()
    (precious / "final.pt").write_text("my notes")
    (tmp_path / "runs").mkdir()
    (tmp_path / "runs" / "zara1-probabilistic").symlink_to(precious)
    with pytest.raises(OutputError, match="is a symbolic link; refusing to train into it"):
        train_and_ship(data_root, "zara1", epochs=1, out_dir=tmp_path / "runs", limit_scenes=20)
    (tmp_path / "runs" / "zara1-probabilistic").unlink()
    shutil.copytree(precious, tmp_path / "runs" / "zara1-probabilistic")
    with pytest.raises(OutputError, match=r"final\.pt is not a file agcnn train wrote"):
        train_and_ship(data_root, "zara1", epochs=1, out_dir=tmp_path / "runs", limit_scenes=20)
    assert (precious / "final.pt").read_text() == "my notes"  # before: replaced by a checkpoint
    from agcnn.train import TrainConfig, train  # the Python API too: --no-resume removes last.pt and log.jsonl

    (tmp_path / "mine").mkdir()
    (tmp_path / "mine" / "log.jsonl").write_text("my lab journal\n")
    with pytest.raises(OutputError, match=r"log\.jsonl is not a file agcnn train wrote"):
        train(TrainConfig(split="zara1", epochs=1, limit_scenes=20), data_root, tmp_path / "mine", resume=False,
              progress=False)
    assert (tmp_path / "mine" / "log.jsonl").read_text() == "my lab journal\n"
    (tmp_path / "killed").mkdir()  # a run killed while writing its first log line is still resumed, not refused
    (tmp_path / "killed" / "log.jsonl").write_text('{"epoch": 0, "train_loss": 1.2, "val_ad')
    train(TrainConfig(split="zara1", epochs=1, limit_scenes=20), data_root, tmp_path / "killed", progress=False)
    assert json.loads((tmp_path / "killed" / "log.jsonl").read_text().splitlines()[0])["epoch"] == 0


def test_a_results_file_inside_the_data_and_a_linked_checkpoint_upgrade_are_refused(tmp_path, capsys, data_root):
    from agcnn.checkpoint import PRETRAINED_DIR

    (tmp_path / "data" / "citr").mkdir(parents=True)
    summary = tmp_path / "data" / "citr" / "summary.json"
    summary.write_text('{"files": []}')  # a dataset's manifest: JSON, but not a result
    assert main(["experiment", "on-vehicle", "--data", str(tmp_path / "data"), "--json", str(summary)]) == 2
    assert "lies inside --data" in capsys.readouterr().err and summary.read_text() == '{"files": []}'
    assert main(["evaluate", "--data", "", "--json", str(tmp_path / "out.json")]) == 2  # an empty AGCNN_DATA is no path,
    assert "no data path" in capsys.readouterr().err  # not the current folder holding every relative --json
    link = tmp_path / "current.pt"
    link.symlink_to(PRETRAINED_DIR / "zara1-probabilistic.pt")
    assert main(["upgrade-checkpoint", str(link)]) == 2
    assert "is a symbolic link; upgrade its target" in capsys.readouterr().err


def test_force_replaces_a_checkpoint_only_with_a_checkpoint(tmp_path, capsys):
    from agcnn.checkpoint import PRETRAINED_DIR

    trained = tmp_path / "model.pt"
    shutil.copy(PRETRAINED_DIR / "zara1-deterministic.pt", trained)
    before = trained.read_bytes()
    assert main(["export", "--model", "zara1-deterministic", "--out", str(trained), "--force"]) == 2
    assert "holds a checkpoint" in capsys.readouterr().err and trained.read_bytes() == before  # before: ONNX over it
    onnx = tmp_path / "model.onnx"
    assert main(["export", "--model", "zara1-deterministic", "--out", str(onnx)]) == 0
    assert main(["export", "--model", "zara1-deterministic", "--out", str(onnx), "--force"]) == 0  # ONNX over ONNX


def test_the_run_lock_removes_only_its_own_file(tmp_path):
    from agcnn.files import run_lock

    with run_lock(tmp_path / "run"):
        (tmp_path / "run" / "train.lock").unlink()  # someone's file under the name while the run holds the lock
        (tmp_path / "run" / "train.lock").write_text("not the lock")
    assert (tmp_path / "run" / "train.lock").read_text() == "not the lock"
