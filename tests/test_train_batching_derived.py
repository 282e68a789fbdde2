"""ConditionBuilder derives a modality the batch lacks from the window's motion (``ModalitySpec.from_motion``)."""

from __future__ import annotations

import pytest
import torch
from plugin_fixtures import constant_plugin_module
from test_train_batching import train_dataset_dir  # noqa: F401  (shared session fixture)

from omg_core.errors import PluginError
from omg_core.model import Condition
from omg_core.model.denoiser import OMGDenoiser
from omg_core.testing import registered_modality
from omg_core.train.batching import ConditionBuilder
from omg_core.plugins import resolve_modalities

CPU = torch.device("cpu")


@pytest.fixture(scope="module")
def window_batch(train_dataset_dir):  # noqa: F811
    from omg_core.data import WindowDataset

    return WindowDataset(train_dataset_dir, split="train").get_batch(list(range(0, 80, 10)))  # 8 windows


def test_pico_is_derived_from_the_window_proxy_devices(window_batch):
    from omg_modalities.pico import g1_proxy_pico_keypoints, pico_features

    model = OMGDenoiser("tiny", resolve_modalities(["pico"]))
    builder = ConditionBuilder(model)
    assert builder.derives("pico")
    conditions, _ = builder(window_batch, CPU)
    positions, quaternions = g1_proxy_pico_keypoints(window_batch["qpos"][:, 10:].double())  # (8, 60, 3, 3/4)
    expected = pico_features(positions, quaternions, window_batch["anchor_qpos"].double()).float()  # (8, 60, 18)
    assert torch.equal(conditions["pico"].value, expected)
    assert conditions["pico"].mask.shape == (8, 60) and conditions["pico"].mask.all()
    # a batch that carries pico features uses them, and one without motion falls back to null
    given = torch.randn(8, 60, 18)
    assert torch.equal(builder({**window_batch, "pico": given}, CPU)[0]["pico"].value, given)
    plain = {key: window_batch[key] for key in ("history", "future")}
    assert not builder(plain, CPU)[0]["pico"].mask.any()


def test_modalities_without_from_motion_stay_null(window_batch):
    with registered_modality(constant_plugin_module().ConstantSpec(), plugin_name="constant-null"):
        model = OMGDenoiser("tiny", resolve_modalities(["constant"]))
        builder = ConditionBuilder(model)
        assert not builder.derives("constant")
        assert not builder(window_batch, CPU)[0]["constant"].mask.any()


def _derived_spec(make):
    base = constant_plugin_module().ConstantSpec

    class Derived(base):
        def from_motion(self, window, config):
            return make(window, config)

    return Derived()


def test_a_derived_condition_is_used_and_checked(window_batch):
    def good(window, config):  # the root height per frame, repeated: [B,H,3]
        return Condition(window.future_qpos[..., 2:3].repeat(1, 1, config.dim), torch.ones(window.batch_size, dtype=torch.bool))

    with registered_modality(_derived_spec(good), plugin_name="constant-derived"):
        model = OMGDenoiser("tiny", resolve_modalities(["constant"]))
        condition = ConditionBuilder(model)(window_batch, CPU)[0]["constant"]
        assert torch.equal(condition.value[..., 0], window_batch["qpos"][:, 10:, 2])
        assert condition.mask.all()


@pytest.mark.parametrize(
    ("make", "message"),
    [
        (lambda w, c: Condition(torch.zeros(w.batch_size, 5, c.dim), torch.ones(w.batch_size, dtype=torch.bool)),
         r"value must be \[B,H,input_dim\] = \[8,60,3\], got \[8, 5, 3\]"),
        (lambda w, c: Condition(torch.zeros(3, 60, c.dim), torch.ones(3, dtype=torch.bool)), "expected batch 8"),
        (lambda w, c: torch.zeros(w.batch_size, 60, c.dim), "must return a Condition or None, got Tensor"),
        (lambda w, c: Condition(torch.full((w.batch_size, 60, c.dim), float("nan")),
                                torch.ones(w.batch_size, dtype=torch.bool)), "non-finite"),
    ],
)
def test_a_wrong_derived_condition_names_the_modality_and_plugin(window_batch, make, message):
    with registered_modality(_derived_spec(make), plugin_name="constant-broken-derivation"):
        model = OMGDenoiser("tiny", resolve_modalities(["constant"]))
        with pytest.raises(PluginError, match=message) as excinfo:
            ConditionBuilder(model)(window_batch, CPU)
    assert "modality 'constant' (plugin 'constant-broken-derivation'): from_motion()" in str(excinfo.value)


def test_window_motion_is_shape_checked(window_batch):
    model = OMGDenoiser("tiny", resolve_modalities(["pico"]))
    with pytest.raises(Exception, match=r"batch\['qpos'\]: expected \[B=8,70,36\]"):
        ConditionBuilder(model)({**window_batch, "qpos": window_batch["qpos"][:, :60]}, CPU)
