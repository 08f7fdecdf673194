import re

import numpy as np
import pytest
import torch
from conftest import write_rows

from agcnn.data import (
    PHASES,
    DataError,
    batch_order,
    cut_scenes,
    cut_strided,
    load_files,
    load_split,
    make_batch,
    parse_number,
    read_trajectory_file,
    resolve_data_root,
)


def test_tiny_file_scene_counts(tmp_path):
    # frames 0..5 (step 10), obs 2 + pred 2 = windows of 4 frames: starts at frames 0, 10, 20.
    # ped 1 in all frames, ped 2 in frames 0..30, ped 3 in frames 20..50 (gap-free), ped 4 only frame 0.
    rows = []
    for f in range(6):
        rows.append((f * 10, 1, f * 1.0, 0.0))
        if f <= 3:
            rows.append((f * 10, 2, f * 1.0, 1.0))
        if f >= 2:
            rows.append((f * 10, 3, 5.0, f * 0.5))
    rows.append((0, 4, 9.0, 9.0))
    path = write_rows(tmp_path / "tiny.txt", rows)
    scenes = load_files([path], obs_len=2, pred_len=2)
    # window 0 (frames 0-30): peds 1, 2; window 1 (10-40): ped 1 only -> dropped; window 2 (20-50): peds 1, 3
    assert len(scenes) == 2
    assert scenes.sizes.tolist() == [2, 2]
    assert scenes.ped_ids.tolist() == [1.0, 2.0, 1.0, 3.0]
    assert scenes.first_frames.tolist() == [0.0, 20.0]
    assert torch.allclose(scenes.scene(1)[1, :, 1], torch.tensor([1.0, 1.5, 2.0, 2.5], dtype=torch.float64))


def test_median_step_ignores_standing_pedestrians(tmp_path):
    # peds 1 and 2 walk 0.6 m per step, ped 3 0.3 m, ped 4 stands: median of the walkers' steps is 0.6
    rows = [(f * 10, pid, f * pace, float(pid)) for f in range(4) for pid, pace in ((1, 0.6), (2, 0.6), (3, 0.3), (4, 0.0))]
    scenes = load_files([write_rows(tmp_path / "pace.txt", rows)], obs_len=2, pred_len=2)
    assert scenes.median_step() == pytest.approx(0.6, abs=1e-5)
    assert np.isnan(load_files([write_rows(tmp_path / "still.txt", [(f * 10, p, 0.0, float(p)) for f in range(4)
                                                                    for p in (1, 2)])], 2, 2).median_step())


def test_windows_walk_unique_frames_not_frame_ids():
    # a jump in frame ids (0, 10, 500, 510) is ignored: the 4 rows form one consecutive window
    data = np.array([[f, p, f / 10.0, p] for f in (0, 10, 500, 510) for p in (1, 2)], dtype=float)
    positions, sizes, _, first = cut_scenes(data, obs_len=2, pred_len=2)
    assert sizes.tolist() == [2] and first.tolist() == [0.0]
    assert positions.shape == (2, 4, 2)


def test_frame_stride_steps_over_every_other_frame(tmp_path):
    # frames 0..6 (ids step 10); obs 2 + pred 1 at stride 2 span 5 frames: windows start at frame indices 0, 1, 2.
    # ped 1 everywhere (x = frame index), ped 2 only on even frame indices, ped 3 on frame indices 1..5
    rows = [(f * 10, 1, float(f), 0.0) for f in range(7)]
    rows += [(f * 10, 2, float(f), 1.0) for f in range(0, 7, 2)]
    rows += [(f * 10, 3, float(f), 2.0) for f in range(1, 6)]
    scenes = load_files([write_rows(tmp_path / "stride.txt", rows)], obs_len=2, pred_len=1, min_peds=2, strict=False,
                        stride=2)
    # window at 0 (frames 0, 2, 4): peds 1, 2; at 1 (1, 3, 5): peds 1, 3; at 2 (2, 4, 6): peds 1, 2
    assert scenes.first_frames.tolist() == [0.0, 10.0, 20.0]
    assert scenes.ped_ids.tolist() == [1.0, 2.0, 1.0, 3.0, 1.0, 2.0]
    assert scenes.scene(1)[:, :, 0].tolist() == [[1.0, 3.0, 5.0], [1.0, 3.0, 5.0]]
    assert scenes.scene(2)[1, :, 1].tolist() == [1.0, 1.0, 1.0]
    # stride 1: ped 2 is never in 3 consecutive frames; ped 3 joins ped 1 in the windows starting at 1, 2, 3
    assert load_files([tmp_path / "stride.txt"], 2, 1, stride=1).first_frames.tolist() == [10.0, 20.0, 30.0]
    assert len(load_files([tmp_path / "stride.txt"], 2, 1, stride=np.int64(2))) == 3  # any integer type
    for bad in (0, -1, True, 2.0):
        with pytest.raises(ValueError, match="frame stride"):
            load_files([tmp_path / "stride.txt"], 2, 1, stride=bad)
    with pytest.raises(ValueError, match="frame stride"):
        cut_strided(np.array(rows, dtype=float), 2, 1, stride=0)
    with pytest.raises(DataError, match="at stride 9"):
        load_split(write_rows(tmp_path / "root" / "s" / "val" / "a.txt", rows).parents[2], "s", "val", 2, 1, stride=9)


def test_standard_counts_match_reference_loader(data_root):
    expected = {"eth": (70, 181), "hotel": (301, 1053), "univ": (947, 24334), "zara1": (602, 2253),
                "zara2": (921, 5833)}
    for split, (scenes, peds) in expected.items():
        test = load_split(data_root, split, "test")
        assert (len(test), test.num_peds) == (scenes, peds), split


@pytest.mark.parametrize(
    "line, message",
    [
        ("10\t1\t2.0\n", "expected 4 columns"),
        ("10\t1\tabc\t2.0\n", "not a number"),
        ("10\t1\tnan\t2.0\n", "non-finite"),
        ("10\t1\t1_000\t2.0\n", "not a number"),  # float() reads 1000
        ("10\t1\t\u0661\u0662\t2.0\n", "not a number"),  # Arabic-Indic digits: float() reads 12
        ("10\t1\t0x10\t2.0\n", "not a number"),
        ("10\t12345678901234567\t1.0\t2.0\n", r"ped_id 12345678901234567 is not below 2\^53"),  # reads as ...68
        ("0\t1\t1.0\t1.0\n", "duplicate row for frame 0 ped 1"),
    ],
)
def test_bad_rows_name_file_and_line(tmp_path, line, message):
    path = tmp_path / "bad.txt"
    path.write_text("0\t1\t1.0\t1.0\n0\t2\t1.0\t1.0\n" + line)
    with pytest.raises(DataError, match=rf"bad.txt:3: .*{message}|bad.txt:3: {message}"):
        read_trajectory_file(path)


def test_parse_number_takes_decimal_text_only():
    assert [parse_number(t) for t in ("3", "-2.5", "+.5", "7.", "1e-3", "-1.5E+02", " 4.25 ")] == [
        3.0, -2.5, 0.5, 7.0, 0.001, -150.0, 4.25]
    assert np.isnan(parse_number("NaN")) and parse_number("-inf") == -np.inf  # the callers refuse them by name
    for text in ("1_000", "\u0661\u0662", "0x10", "", "1e", "1.2.3", "--1", "infinit"):
        with pytest.raises(ValueError, match="not a decimal number"):
            parse_number(text)


def test_a_citr_file_with_a_digit_separator_is_refused_by_line(tmp_path):
    from agcnn.vehicle import read_citr

    path = tmp_path / "clip_traj_ped_filtered.csv"
    path.write_text("id,frame,label,x_est,y_est\n1,101,ped,24.2,19.7\n1,102,ped,2_4.2,19.7\n1,103,ped\n")
    with pytest.raises(DataError, match=r"clip_traj_ped_filtered\.csv:3: not a number"):
        read_citr(path, ("id", "frame", "x_est", "y_est"))
    path.write_text("id,frame,label,x_est,y_est\n1,101,ped,24.2,19.7\n1,103,ped\n")  # a short row
    with pytest.raises(DataError, match=r"clip_traj_ped_filtered\.csv:3: not a number"):
        read_citr(path, ("id", "frame", "x_est", "y_est"))


def test_missing_and_empty_splits(tmp_path):
    with pytest.raises(DataError, match=r"missing split folder \S+ \(expected <data>/<split>/\{train,val,test\}/\*\.txt\)$"):
        load_split(tmp_path, "zara1", "test")
    (tmp_path / "zara1" / "test").mkdir(parents=True)
    with pytest.raises(DataError, match=r"zara1 has test only$"):  # no command's hint for a folder of unknown origin
        load_split(tmp_path, "zara1", "val")
    # what agcnn label leaves when no walk starts in the validation part: say so, not only "missing"
    (tmp_path / "agcnn-manifest.json").write_text("{}")
    with pytest.raises(DataError, match=r"zara1 has test only: agcnn label writes a part only when a walk starts"):
        load_split(tmp_path, "zara1", "val")
    (tmp_path / "agcnn-manifest.json").unlink()
    (tmp_path / "zara1" / "summary.json").write_text("{}")  # agcnn vehicle-view's dataset (before: label was blamed)
    with pytest.raises(DataError, match=r"zara1 has test only: agcnn vehicle-view cuts each session"):
        load_split(tmp_path, "zara1", "val")
    (tmp_path / "zara1" / "summary.json").unlink()
    with pytest.raises(DataError, match=r"holds no \.txt files"):
        load_split(tmp_path, "zara1", "test")
    write_rows(tmp_path / "zara1" / "test" / "short.txt", [(0, 1, 0.0, 0.0), (10, 1, 1.0, 0.0)])
    with pytest.raises(DataError, match="no scene with 2\\+ pedestrians"):
        load_split(tmp_path, "zara1", "test")
    empty = tmp_path / "empty.txt"
    empty.write_text("\n")
    with pytest.raises(DataError, match=r"empty\.txt: file holds no trajectory rows"):
        read_trajectory_file(empty)


def test_data_root_from_env(monkeypatch, tmp_path):
    monkeypatch.setenv("AGCNN_DATA", str(tmp_path))
    assert resolve_data_root(None) == tmp_path
    monkeypatch.delenv("AGCNN_DATA")
    with pytest.raises(DataError, match="pass --data or set AGCNN_DATA"):
        resolve_data_root(None)


def test_batches_pad_and_cover_every_scene_once(data_root):
    scenes = load_split(data_root, "zara1", "val")
    batches = batch_order(scenes, 64, shuffle=True, generator=torch.Generator().manual_seed(1))
    seen = torch.cat(batches).sort().values
    assert torch.equal(seen, torch.arange(len(scenes)))
    batch = make_batch(scenes, batches[0])
    sizes = scenes.sizes[batches[0]]
    assert batch.mask.sum(1).tolist() == sizes.tolist()
    scene = scenes.scene(int(batches[0][0]))
    assert torch.allclose(batch.positions[0, : sizes[0]].double() + batch.origin[0], scene, atol=1e-5)
    assert torch.allclose(batch.origin[0], scene[:, scenes.obs_len - 1].mean(0))  # centroid at the last observation
    assert (batch.positions[~batch.mask] == 0).all()


def test_download_extracts_the_split_layout(tmp_path):
    import zipfile

    from agcnn.download import download_eth_ucy
    from agcnn.files import OutputError

    archive = tmp_path / "repo.zip"
    with zipfile.ZipFile(archive, "w") as zf:
        zf.writestr("Social-STGCNN-master/datasets/zara1/test/crowds_zara01.txt", "0\t1\t1.0\t2.0\n")
        zf.writestr("Social-STGCNN-master/datasets/zara1/train/a.txt", "0\t1\t1.0\t2.0\n")
        zf.writestr("Social-STGCNN-master/README.md", "not data")
        zf.writestr("Social-STGCNN-master/datasets/raw/all_data/x.txt", "skipped: not a split")
        zf.writestr("Social-STGCNN-master/datasets/zara1/evil/c.txt", "skipped: not a phase")
    out = download_eth_ucy(tmp_path / "data", url=archive.as_uri())
    assert sorted(p.relative_to(out).as_posix() for p in out.rglob("*.txt")) == [
        "zara1/test/crowds_zara01.txt", "zara1/train/a.txt"]
    elsewhere, linked = tmp_path / "elsewhere", tmp_path / "linked"
    elsewhere.mkdir()
    linked.mkdir()
    (linked / "zara1").symlink_to(elsewhere)  # a linked sub-folder of --out leads outside it: not written through
    with pytest.raises(OutputError, match=r"leads outside .*linked"):
        download_eth_ucy(linked, url=archive.as_uri())
    assert list(elsewhere.iterdir()) == []
    empty = tmp_path / "empty.zip"
    with zipfile.ZipFile(empty, "w") as zf:
        zf.writestr("README.md", "")
    with pytest.raises(ValueError, match="no datasets/<split>/<phase>"):
        download_eth_ucy(tmp_path / "none", url=empty.as_uri())


UTM = np.array([333_000.0, 6_250_000.0])  # a UTM-like origin: float32 spacing there is 0.5 m


def test_world_coordinates_survive_loading_batching_and_evaluation(tmp_path, data_root):
    from agcnn.evaluate import evaluate, network_forecaster
    from agcnn.model import AttentionalGCNN, ModelConfig

    source = data_root / "zara1" / "test" / "crowds_zara01.txt"
    rows = read_trajectory_file(source)
    rows[:, 2:4] += UTM
    shifted = write_rows(tmp_path / "utm.txt", [(f"{f:g}", f"{p:g}", f"{x:.4f}", f"{y:.4f}") for f, p, x, y in rows])
    near, far = load_files([source]), load_files([shifted])
    assert far.positions.dtype == torch.float64
    assert torch.allclose(far.positions - torch.from_numpy(UTM), near.positions, atol=1e-6)
    assert far.fingerprint() != near.fingerprint() and near.fingerprint() == load_files([source]).fingerprint()
    a, b = make_batch(near, [0, 5, 300]), make_batch(far, [0, 5, 300])
    assert b.positions.dtype == torch.float32 and (b.positions - a.positions).abs().max() < 1e-4
    assert torch.allclose(b.origin - a.origin, torch.from_numpy(UTM).expand(3, 2), atol=1e-6)
    first = slice(0, int(far.sizes[0]))
    assert torch.allclose(b.positions[0, first].double() + b.origin[0], far.scene(0), atol=1e-4)
    torch.manual_seed(3)
    model = AttentionalGCNN(ModelConfig())
    metrics = [evaluate(network_forecaster(model, num_samples=0), s, seeds=(0,)) for s in (near, far)]
    for name in ("ade", "fde", "nll", "position_nll"):
        assert metrics[1][name] == pytest.approx(metrics[0][name], abs=1e-4), name


def test_reader_takes_comments_one_header_and_commas(tmp_path):
    plain = tmp_path / "plain.txt"
    plain.write_text("0\t1\t1.0\t2.0\n0\t2\t3.0\t4.0\n10\t1\t1.5\t2.0\n")
    expected = read_trajectory_file(plain)
    variants = {
        "comments.txt": "# recorded 2024-05-01\n0 1 1.0 2.0  # first\n\n0 2 3.0 4.0\n# 0 3 9 9\n10 1 1.5 2.0\n",
        "header.txt": "frame\tped_id\tx\ty\n0\t1\t1.0\t2.0\n0\t2\t3.0\t4.0\n10\t1\t1.5\t2.0\n",
        "reordered.csv": "# x first\nx, y, ped, frame\n1.0, 2.0, 1, 0\n3.0, 4.0, 2, 0\n1.5, 2.0, 1, 10\n",
        "crlf.csv": "frame,ped_id,x,y\r\n0,1,1.0,2.0\r\n0,2,3.0,4.0\r\n10,1,1.5,2.0\r\n",
        "latin1-comment.txt": "# caf\xe9\n0 1 1.0 2.0\n0 2 3.0 4.0\n10 1 1.5 2.0\n",
    }
    for name, text in variants.items():
        path = tmp_path / name
        path.write_bytes(text.encode("latin-1"))
        assert np.array_equal(read_trajectory_file(path), expected), name
    for name, text in {"bom.txt": "0\t1\t1.0\t2.0\n0\t2\t3.0\t4.0\n10\t1\t1.5\t2.0\n",  # as Excel and Notepad save
                       "bom-header.csv": "frame,ped_id,x,y\r\n0,1,1.0,2.0\r\n0,2,3.0,4.0\r\n10,1,1.5,2.0\r\n"}.items():
        (tmp_path / name).write_bytes(b"\xef\xbb\xbf" + text.encode())
        assert np.array_equal(read_trajectory_file(tmp_path / name), expected), name


@pytest.mark.parametrize("text, message", [
    ("frame ped_id x y\nframe ped_id x y\n0 1 1 1\n", "bad.txt:2: not a number"),  # only one header
    ("frame ped x z\n0 1 1 1\n", r"bad.txt:1: header .* unknown \['z'\]"),
    ("frame,ped_id,x,y\n0,1,1,1\n0 2 1 1\n", "bad.txt:3: expected 4 columns"),  # the separator is the file's
    ("0 1 1 1\n0 2 1 \xff\n", "bad.txt:2: not UTF-8 text \\(byte 0xff at column 7\\)"),
])
def test_reader_errors_name_file_and_line(tmp_path, text, message):
    path = tmp_path / "bad.txt"
    path.write_bytes(text.encode("latin-1"))
    with pytest.raises(DataError, match=message):
        read_trajectory_file(path)


def test_reader_reads_agcnn_predicts_own_csv(tmp_path):
    from agcnn.cli import main

    assert main(["predict", "--samples", "3", "--out", str(tmp_path / "out")]) == 0
    csv_path = next(tmp_path.glob("out*.csv"))
    rows = read_trajectory_file(csv_path)  # the 'point' rows: 4 pedestrians × 12 future frames
    assert rows.shape == (4 * 12, 4)
    summary = __import__("json").loads(next(tmp_path.glob("out*.json")).read_text())
    point = np.asarray(summary["point"])  # (N, 12, 2), pedestrians in ped_ids order
    for i, pid in enumerate(summary["ped_ids"]):
        mine = rows[rows[:, 1] == pid]
        assert np.allclose(mine[np.argsort(mine[:, 0]), 2:], point[i], atol=1e-4)


def test_directories_named_txt_are_skipped_and_refused_by_the_reader(tmp_path):
    folder = tmp_path / "zara1" / "test"
    (folder / "a.txt").mkdir(parents=True)
    with pytest.raises(DataError, match=r"holds no \.txt files"):
        load_split(tmp_path, "zara1", "test")
    with pytest.raises(DataError, match=r"a\.txt: is a directory"):
        read_trajectory_file(folder / "a.txt")
    write_rows(folder / "b.txt", [(10 * f, p, 0.4 * f, float(p)) for f in range(20) for p in (1, 2)])
    assert len(load_split(tmp_path, "zara1", "test")) == 1


def _walk(frames):
    return [(f, p, 0.04 * f, float(p)) for f in frames for p in (1, 2)]


def test_uneven_frame_ids_warn_with_file_and_frames_and_strict_cuts_at_holes(tmp_path):
    frames = list(range(0, 200, 10)) + list(range(960, 1160, 10))  # a 7.6 s hole between 190 and 960
    path = write_rows(tmp_path / "hole.txt", _walk(frames))
    with pytest.warns(UserWarning, match=r"hole.txt: uneven frame ids: 1 hole\(s\) \(frames 190-960\)"):
        standard = load_files([path], obs_len=8, pred_len=12)
    assert len(standard) == 21  # 40 unique frames, windows of 20 walk straight across the hole
    strict = load_files([path], obs_len=8, pred_len=12, strict=True)
    assert len(strict) == 2 and strict.first_frames.tolist() == [0.0, 960.0]  # one window each side
    jitter = write_rows(tmp_path / "jitter.txt", _walk([0, 10, 20, 31, 40, 50, 60, 70]))
    with pytest.warns(UserWarning, match=r"jitter.txt: .*2 jittered frame id\(s\) \(frames 20-31, 31-40\)"):
        load_files([jitter], obs_len=2, pred_len=2)
    change = write_rows(tmp_path / "rate.txt", _walk(list(range(0, 100, 10)) + list(range(106, 160, 6))))
    with pytest.warns(UserWarning, match=r"rate.txt: .*frame step 6 instead of 10 over frames 106-154"):
        load_files([change], obs_len=2, pred_len=2)
    assert len(load_files([change], obs_len=2, pred_len=2, strict=True)) == 7  # windows of 4 frames at step 10 only


def test_even_files_load_without_warnings(tmp_path, recwarn):
    load_files([write_rows(tmp_path / "even.txt", _walk(range(0, 200, 10)))], obs_len=8, pred_len=12)
    assert not [w for w in recwarn if "uneven" in str(w.message)]


def test_strict_frames_flag_reaches_training_data(tmp_path, monkeypatch, capsys):
    import agcnn.data
    from agcnn.cli import main

    monkeypatch.setattr(agcnn.data, "STRICT_FRAMES", False)  # restored after the flag sets it
    rows = [(f, p, 0.04 * f + p, float(p)) for f in list(range(0, 300, 10)) + list(range(900, 1200, 10)) for p in (1, 2)]
    for phase in PHASES:
        write_rows(tmp_path / "data" / "zara1" / phase / "walk.txt", rows)
    assert main(["train", "--data", str(tmp_path / "data"), "--splits", "zara1", "--head", "deterministic",
                 "--epochs", "1", "--alpha", "0.5", "--out", str(tmp_path / "runs"), "--strict-frames"]) == 0
    assert re.search(r"^agcnn train: warning: .*walk\.txt: uneven frame ids: 1 hole\(s\) \(frames 290-900\); "
                     r"windows are cut there \(strict\)$", capsys.readouterr().err, re.M)
    meta = torch.load(tmp_path / "runs" / "zara1-deterministic" / "final.pt", weights_only=True)
    strict = load_split(tmp_path / "data", "zara1", "train", strict=True)
    assert len(strict) == 22 and len(load_split(tmp_path / "data", "zara1", "train", strict=False)) == 41
    assert meta["test"]["scenes"] == 22


def test_the_cli_names_three_uneven_files_and_counts_the_rest(tmp_path, monkeypatch, capsys):
    from agcnn.cli import main

    rows = [(f, p, 0.04 * f + p, float(p)) for f in list(range(0, 300, 10)) + list(range(900, 1200, 10)) for p in (1, 2)]
    for phase in PHASES:
        for name in ("a", "b"):
            write_rows(tmp_path / "zara1" / phase / f"{name}.txt", rows)
    monkeypatch.delenv("AGCNN_DEBUG", raising=False)
    assert main(["info", "--data", str(tmp_path), "--splits", "zara1"]) == 0
    warned = [line for line in capsys.readouterr().err.splitlines() if "warning" in line]
    assert len(warned) == 4 and all("uneven frame ids: 1 hole(s)" in line for line in warned[:3])
    assert warned[3] == "agcnn info: warning: 3 more files have uneven frame ids, read the same way " \
                        "(AGCNN_DEBUG=1 lists each)"
    monkeypatch.setenv("AGCNN_DEBUG", "1")
    assert main(["info", "--data", str(tmp_path), "--splits", "zara1"]) == 0
    assert capsys.readouterr().err.count("uneven frame ids: 1 hole(s)") == 6
    monkeypatch.setenv("RANK", "1")  # RANK alone is no torchrun launch (distributed.setup needs WORLD_SIZE > 1)
    assert main(["info", "--data", str(tmp_path), "--splits", "zara1"]) == 0
    assert capsys.readouterr().err.count("uneven frame ids: 1 hole(s)") == 6
    monkeypatch.setenv("WORLD_SIZE", "2")  # another rank of a launch: rank 0 prints the same warnings
    assert main(["info", "--data", str(tmp_path), "--splits", "zara1"]) == 0
    assert "warning" not in capsys.readouterr().err


def test_unix_time_frame_ids_are_even_despite_float64_rounding(tmp_path, recwarn):
    # 10 Hz frames written as Unix seconds: the text is even, the float64 gaps differ in their last bits (1e-7)
    frames = [f"{1.7e9 + 0.1 * k:.1f}" for k in range(60)]
    path = tmp_path / "unix.txt"
    path.write_text("".join(f"{f}\t{p}\t{p + 0.05 * k:.3f}\t0.0\n" for k, f in enumerate(frames) for p in (1, 2)))
    assert len(load_files([path], strict=True)) == len(load_files([path])) == 41  # every window kept
    assert not [w for w in recwarn if "uneven" in str(w.message)]
    holed = tmp_path / "unix_hole.txt"  # a real hole is still one
    holed.write_text("".join(f"{f}\t{p}\t{p + 0.05 * k:.3f}\t0.0\n" for k, f in enumerate(frames) if k != 30
                             for p in (1, 2)))
    with pytest.warns(UserWarning, match=r"unix_hole.txt: uneven frame ids: 1 hole\(s\)"):
        assert len(load_files([holed], strict=True)) == 11 + 10  # windows of 20 in frames 0-29 and in 31-59


def test_citr_files_name_true_lines_take_excel_saves_and_refuse_repeats(tmp_path):
    from agcnn.vehicle import SensorConfig, citr_clip, read_citr

    path = tmp_path / "clip_traj_ped_filtered.csv"
    path.write_text("id,frame,label,x_est,y_est\n1,101,ped,24.2,19.7\n\n\n1,102,ped,abc,19.7\n")
    with pytest.raises(DataError, match=r"clip_traj_ped_filtered\.csv:5: not a number"):  # before: :3 (blanks skipped)
        read_citr(path, ("id", "frame", "x_est", "y_est"))
    path.write_bytes(b"\xef\xbb\xbfid, frame, label, x_est, y_est\n1,101,ped,24.2,19.7\n")  # Excel: BOM, spaces
    rows, lines = read_citr(path, ("id", "frame", "x_est", "y_est"))
    assert rows.tolist() == [[1.0, 101.0, 24.2, 19.7]] and lines.tolist() == [2]
    path.write_bytes(b"id,frame,label,x_est,y_est\n1,101,caf\xe9,24.2,19.7\n")
    with pytest.raises(DataError, match=r"clip_traj_ped_filtered\.csv: not UTF-8 text \(byte 0xe9"):
        read_citr(path, ("id", "frame", "x_est", "y_est"))
    walk = "".join(f"1,{f},ped,{0.05 * (f - 100):.2f},0.0\n" for f in range(100, 140))
    path.write_text("id,frame,label,x_est,y_est\n" + walk + "1,110,ped,50.0,0.0\n")  # before: a 6 m spike, silently
    with pytest.raises(DataError, match=r"clip_traj_ped_filtered\.csv:42: pedestrian and frame 1 110 again "
                                        r"\(first at line 12\)"):
        citr_clip(path, SensorConfig())
    cart = tmp_path / "clip_traj_veh_filtered.csv"
    path.write_text("id,frame,label,x_est,y_est\n" + walk)
    cart.write_text("frame,x_est,y_est,psi_est\n100,0,0,0\n\n101,0.1,0,0\n100,0.2,0,0\n")
    with pytest.raises(DataError, match=r"clip_traj_veh_filtered\.csv:5: frame 100 again \(first at line 2\)"):
        citr_clip(path, SensorConfig())
