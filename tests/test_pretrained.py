import numpy as np
import pytest
from torch.utils.data import Subset

from hstorch import create_model
from hstorch.data import eth_ucy
from hstorch.data.dataset import WindowDataset
from hstorch.eval.runner import evaluate
from hstorch.models.hst.pretrained import list_pretrained, pretrained_info, pretrained_path


def test_shipped_models_load_and_are_small():
    names = list_pretrained()
    assert "eth_ucy-zara1" in names
    for name in names:
        assert pretrained_path(name).stat().st_size < 5 * 2**20
        m = create_model("hst", pretrained=name)
        assert m.cfg.num_modes == 20 and not m.training
        info = pretrained_info(name)
        assert info["scene"] == name.split("-", 1)[1] and info["step"] > 0
    with pytest.raises(ValueError, match="unknown pretrained"):
        pretrained_info("eth_ucy-mars")


@pytest.mark.parametrize("name", [n for n in list_pretrained() if n.startswith("eth_ucy-")])
def test_shipped_model_beats_sampled_cv_on_validation(eth_ucy_root, name):
    scene = name.split("-", 1)[1]
    ds = WindowDataset(eth_ucy.load_split(eth_ucy_root, scene, "val"), eth_ucy.PROTOCOL)
    sub = Subset(ds, np.linspace(0, len(ds) - 1, 40).astype(int).tolist())  # 40 windows, evenly spaced
    hst = evaluate(create_model("hst", pretrained=name), sub, progress=False)
    cv = evaluate(create_model("constant-velocity-sampled"), sub, progress=False)
    assert hst["min_ade"] < cv["min_ade"] and hst["min_fde"] < cv["min_fde"]
