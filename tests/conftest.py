import os
from pathlib import Path

import pytest
import torch

REPO = Path(__file__).resolve().parents[1]


@pytest.fixture(scope="session")
def data_root() -> Path:
    """The ETH/UCY splits: $AGCNN_DATA, else ../shared/datasets/eth_ucy beside the repo."""
    root = Path(os.environ.get("AGCNN_DATA", REPO.parent / "shared" / "datasets" / "eth_ucy")).resolve()  # tests chdir
    if not (root / "zara1" / "test").is_dir():
        pytest.fail(f"ETH/UCY data not found at {root}: set AGCNN_DATA")
    return root


@pytest.fixture(scope="session")
def anchor_root(data_root: Path) -> Path:
    root = Path(os.environ.get("AGCNN_ANCHORS", data_root.parents[1] / "anchors" / "social-stgcnn"))
    if not (root / "eth" / "val_best.pth").is_file():
        pytest.skip(f"official Social-STGCNN weights not found at {root}: get them with 'agcnn download --anchors DIR' "
                    "and set AGCNN_ANCHORS=DIR (README, 'Data')")
    return root


@pytest.fixture(autouse=True)
def _seed():
    torch.manual_seed(0)


def write_rows(path: Path, rows) -> Path:
    path.parent.mkdir(parents=True, exist_ok=True)
    path.write_text("".join("\t".join(str(v) for v in row) + "\n" for row in rows))
    return path
