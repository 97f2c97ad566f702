"""Fast-SCNN contract, model registry, checkpoints, augmentation, datasets, batched prediction."""

import copy

import numpy as np
import pytest
import torch
import torch.nn.functional as F

from scenecl.benchmark.config import AugmentConfig, ModelConfig
from scenecl.benchmark.data.augment import augment
from scenecl.benchmark.data.datasets import IGNORE_INDEX, SegmentationDataset
from scenecl.benchmark.errors import ConfigError, UserError
from scenecl.benchmark.models.checkpoint import (
    check_compatible,
    load_checkpoint,
    model_from_checkpoint,
    save_checkpoint,
)
from scenecl.benchmark.models.inference import inference_copy
from scenecl.benchmark.models.prediction import predict
from scenecl.benchmark.models.registry import build_model, register_model


@pytest.fixture(scope="module")
def net():
    torch.manual_seed(0)
    return build_model(ModelConfig())


def test_output_shape_and_parameter_count(net):
    x = torch.rand(2, 3, 64, 96)
    assert net(x).shape == (2, 40, 64, 96)
    n = sum(p.numel() for p in net.parameters())
    assert 1.0e6 <= n <= 1.3e6, n


def test_encode_decode_contract(net):
    net.eval()
    x = torch.rand(1, 3, 64, 64)
    with torch.no_grad():
        feats = net.encode(x)
        assert feats.shape == (1, 128, 8, 8)  # 1/8 resolution
        torch.testing.assert_close(net.decode(feats, x.shape[-2:]), net(x))
        aux = copy.deepcopy(net.classifier)  # an auxiliary decoder, e.g. for URMA
        torch.testing.assert_close(net.decode(feats, (64, 64), head=aux), net(x))
        assert net.decode(feats, (32, 16)).shape == (1, 40, 32, 16)


def test_aux_heads():
    m = build_model(ModelConfig(aux=True))
    logits, aux = m.forward_with_aux(torch.rand(2, 3, 64, 64))
    assert logits.shape == (2, 40, 64, 64) and [a.shape for a in aux] == [logits.shape] * 2
    assert build_model(ModelConfig()).forward_with_aux(torch.rand(2, 3, 32, 32))[1] == []


@pytest.mark.parametrize("shape", [(1, 3, 100, 96), (1, 3, 64, 90), (1, 1, 64, 64)])
def test_rejects_bad_input_size(net, shape):
    with pytest.raises(ValueError, match="multiples of 32|B×3×H×W"):
        net(torch.rand(*shape))


def test_registry():
    with pytest.raises(ConfigError, match="fast_scnn"):
        build_model(ModelConfig(name="no_such_net"))

    @register_model("tiny_test_net")
    def tiny(num_classes, aux, width=4):
        return torch.nn.Conv2d(3, num_classes, 1)

    assert build_model(ModelConfig(name="tiny_test_net")).out_channels == 40
    with pytest.raises(ConfigError, match="options"):
        build_model(ModelConfig(name="tiny_test_net", options={"depth": 3}))


def test_folded_inference_copy_matches(net):
    m = copy.deepcopy(net)
    for bn in (mod for mod in m.modules() if isinstance(mod, torch.nn.BatchNorm2d)):
        bn.running_mean.uniform_(-0.5, 0.5)  # non-trivial statistics, as after training
        bn.running_var.uniform_(0.5, 2.0)
        bn.weight.data.uniform_(0.5, 1.5)
    m.eval()
    x = torch.rand(2, 3, 64, 96)
    fused = inference_copy(m)
    assert not any(isinstance(mod, torch.nn.BatchNorm2d) for mod in fused.modules())
    assert any(isinstance(mod, torch.nn.BatchNorm2d) for mod in m.modules())  # caller untouched
    with torch.no_grad():
        torch.testing.assert_close(fused(x), m(x), rtol=1e-4, atol=1e-4)


def test_predict_batches_and_pads(net):
    images = np.random.default_rng(0).integers(0, 256, (5, 60, 90, 3), dtype=np.uint8)
    net.train()
    ids = predict(net, images, batch_size=2)
    assert net.training  # predict runs a copy: the caller's network keeps its mode
    assert ids.shape == (5, 60, 90) and ids.dtype == np.uint8
    assert ids.min() >= 1 and ids.max() <= 40  # a network never predicts "undefined"
    # eval mode: the result does not depend on the batching
    np.testing.assert_array_equal(predict(net, images[:3], batch_size=8), ids[:3])
    with pytest.raises(ValueError, match="uint8"):
        predict(net, images.astype(np.float32), 2)


def test_checkpoint_round_trip_and_refusals(tmp_path, net):
    cfg = ModelConfig()
    opt = torch.optim.Adam(net.parameters())
    path = save_checkpoint(tmp_path / "m.pt", net, cfg, (64, 96), config={"a": [1, 2]},
                           metrics={"accuracy": 0.5, "per_class_iou": {1: 0.2}}, epoch=3,
                           optimizer=opt, extra={"rng": torch.Generator().get_state()})
    assert not list(tmp_path.glob(".*.tmp*"))  # atomic write leaves no temp file
    ckpt = load_checkpoint(path)
    assert ckpt["epoch"] == 3 and ckpt["classes"][0] == "wall" and len(ckpt["classes"]) == 40
    assert ckpt["image_size"] == [64, 96] and ckpt["metrics"]["per_class_iou"] == {1: 0.2}
    model, _ = model_from_checkpoint(path, model_cfg=cfg, image_size=(64, 96))
    for (k, a), b in zip(net.state_dict().items(), model.state_dict().values(), strict=True):
        assert torch.equal(a, b), k

    with pytest.raises(UserError, match="num_classes"):
        check_compatible({**ckpt, "num_classes": 20}, path, cfg)
    torch.save({**ckpt, "num_classes": 20}, tmp_path / "other.pt")
    with pytest.raises(UserError, match="NYU40"):
        model_from_checkpoint(tmp_path / "other.pt")
    with pytest.raises(UserError, match="image_size"):
        model_from_checkpoint(path, model_cfg=cfg, image_size=(128, 160))
    other = build_model(ModelConfig(aux=True))
    from scenecl.benchmark.models.checkpoint import load_weights
    with pytest.raises(UserError, match=r"m\.pt.*missing"):
        load_weights(other, ckpt, path)
    (tmp_path / "bad.pt").write_bytes(b"not a checkpoint")
    with pytest.raises(UserError, match="bad.pt"):
        load_checkpoint(tmp_path / "bad.pt")
    torch.save({"state_dict": {}}, tmp_path / "foreign.pt")
    with pytest.raises(UserError, match="not a scenecl checkpoint"):
        load_checkpoint(tmp_path / "foreign.pt")
    with pytest.raises(UserError, match="does not exist"):
        load_checkpoint(tmp_path / "missing.pt")


def test_augment_geometry_is_joint():
    g = torch.Generator().manual_seed(0)
    # an image whose red channel encodes the label: the two must stay aligned after resampling
    labels = torch.randint(0, 40, (6, 4, 6)).repeat_interleave(16, 1).repeat_interleave(16, 2)
    images = (labels.float() / 40).unsqueeze(1).repeat(1, 3, 1, 1)
    cfg = AugmentConfig(color_jitter=0.0, hflip=True, scale=(0.6, 1.6))
    img, lab = augment(images, labels, cfg, g)
    assert img.shape == images.shape and lab.shape == labels.shape and lab.dtype == torch.long
    inside = lab != IGNORE_INDEX
    assert (~inside).any()  # some sample was zoomed out: its border is ignored
    red = img[:, 0]
    agree = (red[inside] * 40 - lab[inside]).abs() < 0.5
    # bilinear vs nearest differ only at block edges; misaligned labels would agree ~1/40
    assert agree.float().mean() > 0.8
    assert (img[:, 0][~inside] == 0).float().mean() > 0.9  # black outside (bar a blended edge)


def test_augment_flip_and_determinism():
    images, labels = torch.rand(4, 3, 32, 64), torch.randint(-1, 40, (4, 32, 64))
    cfg = AugmentConfig(color_jitter=0.0, hflip=True, scale=(1.0, 1.0))
    img, lab = augment(images, labels, cfg, torch.Generator().manual_seed(1))
    for i in range(4):
        flipped = torch.equal(lab[i], labels[i].flip(-1))
        assert flipped or torch.equal(lab[i], labels[i])
        torch.testing.assert_close(img[i], images[i].flip(-1) if flipped else images[i])
    a = augment(images, labels, AugmentConfig(), torch.Generator().manual_seed(2))
    b = augment(images, labels, AugmentConfig(), torch.Generator().manual_seed(2))
    assert torch.equal(a[0], b[0]) and torch.equal(a[1], b[1])
    jit, _ = augment(images, labels, AugmentConfig(hflip=False, scale=(1, 1)))
    assert jit.min() >= 0 and jit.max() <= 1 and not torch.equal(jit, images)


def test_dataset_items():
    images = np.zeros((3, 32, 32, 3), np.uint8)
    images[1] = 255
    labels = np.full((3, 32, 32), 5, np.uint8)
    labels[:, 0] = 0
    ds = SegmentationDataset(images, labels)
    x, y = ds[1]
    assert x.shape == (3, 32, 32) and x.dtype == torch.float32 and x.max() == 1.0
    assert y.dtype == torch.long and y[0].eq(IGNORE_INDEX).all() and y[1].eq(4).all()
    with pytest.raises(ValueError, match="matching"):
        SegmentationDataset(images, labels[:2])


@pytest.mark.parametrize("shape,size", [((2, 5, 16, 20), (128, 160)), ((1, 3, 3, 3), (16, 20)),
                                        ((1, 2, 6, 4), (5, 9))])
def test_resize_bilinear_matches_interpolate(shape, size):
    from scenecl.benchmark.models.resize import resize_bilinear

    with torch.inference_mode():  # the cached weights must serve autograd afterwards
        resize_bilinear(torch.randn(*shape), size)
    x = torch.randn(*shape, requires_grad=True)
    ref = F.interpolate(x, size=size, mode="bilinear", align_corners=False)
    out = resize_bilinear(x.contiguous(memory_format=torch.channels_last), size)
    torch.testing.assert_close(out, ref)
    g = torch.randn_like(ref)
    (grad_ref,) = torch.autograd.grad(ref, x, g)
    (grad,) = torch.autograd.grad(out, x, g)
    torch.testing.assert_close(grad, grad_ref)
