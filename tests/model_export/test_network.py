"""LaserNet network: shapes, in-graph decoding vs service.boxes, normalisation, ONNX export."""

from __future__ import annotations

import json
import math

import numpy as np
import pytest

torch = pytest.importorskip("torch")

from model_export.network import (  # noqa: E402
    LaserNet,
    LaserNetConfig,
    channel_softmax,
    decode_relative_torch,
    point_xy,
    upsample_width_as_conv,
)
from service.boxes import decode_relative  # noqa: E402

TINY = LaserNetConfig(channels=(8, 8, 16), extraction_blocks=1, aggregation_blocks=1)


def random_image(rng: np.random.Generator, b: int = 2, h: int = 4, w: int = 16) -> torch.Tensor:
    """Raw channels of a plausible range image with ~70 % of the cells filled."""
    xyz = np.stack(
        [rng.uniform(2, 60, (b, h, w)), rng.uniform(-20, 20, (b, h, w)), rng.uniform(-2.5, 1, (b, h, w))]
    )
    r = np.linalg.norm(xyz, axis=0)
    theta = np.arctan2(xyz[1], xyz[0])
    mask = (rng.random((b, h, w)) < 0.7).astype(np.float64)
    image = np.stack([r, xyz[2], theta, rng.random((b, h, w)), np.ones_like(r)], axis=1) * mask[:, None]
    return torch.tensor(image, dtype=torch.float32)


def test_decode_matches_service_decode_relative(rng: np.random.Generator) -> None:
    n = 500
    xy = rng.uniform(-70, 70, (n, 2))
    azimuth = rng.uniform(-math.pi, math.pi, n)
    offset = rng.normal(0, 2, (n, 2))
    orientation = rng.normal(0, 1, (n, 2))
    orientation[:5] = 0.0  # ω = 0 → φ = θ in both
    size = rng.uniform(0.3, 12, (n, 2))
    expected = decode_relative(xy, azimuth, offset, orientation, size)
    got = decode_relative_torch(*(torch.tensor(a) for a in (xy, azimuth, offset, orientation, size)))
    np.testing.assert_allclose(got.numpy(), expected, atol=1e-5, rtol=0)


def test_decode_of_a_tiny_orientation_keeps_its_direction_and_a_finite_gradient(
    rng: np.random.Generator,
) -> None:
    """Equation 1 uses ω's direction only: a float32 ω of any length gives numpy's box (a clamp on |ω|²
    shrank the box below |ω| ≈ 1e-15 and lost the heading below 1e-23), and a finite gradient (NaN from
    rsqrt's derivative at |ω| ≈ 1e-15; one NaN spoils the optimiser step). ω = 0 is φ = θ."""
    n = 400
    xy = rng.uniform(-70, 70, (n, 2))
    azimuth = rng.uniform(-math.pi, math.pi, n)
    offset = rng.normal(0, 2, (n, 2))
    scale = 10.0 ** rng.uniform(-36, 3, (n, 1))
    orientation = rng.normal(0, 1, (n, 2)) * scale
    orientation[:4] = 0.0
    orientation[4:8, 1] = 0.0  # one component alone
    size = rng.uniform(0.3, 12, (n, 2))
    expected = decode_relative(xy, azimuth, offset, orientation.astype(np.float32), size)
    inputs = [torch.tensor(a, dtype=torch.float32) for a in (xy, azimuth, offset, orientation, size)]
    inputs[3].requires_grad_(True)
    got = decode_relative_torch(*inputs)
    np.testing.assert_allclose(got.detach().numpy(), expected, atol=1e-4, rtol=0)
    weights = torch.tensor(rng.normal(size=(n, 4, 2)), dtype=torch.float32)
    (got * weights).sum().backward()
    assert torch.isfinite(inputs[3].grad).all()


def test_decode_empty_input() -> None:
    empty = torch.zeros(0, 2, dtype=torch.float64)
    assert decode_relative_torch(empty, torch.zeros(0, dtype=torch.float64), empty, empty, empty).shape == (
        0,
        4,
        2,
    )


def test_point_xy_recovers_points(rng: np.random.Generator) -> None:
    image = random_image(rng).double()
    x, y = point_xy(image)
    r, z, theta = image[:, 0].numpy(), image[:, 1].numpy(), image[:, 2].numpy()
    rho = np.sqrt(np.maximum(r * r - z * z, 0.0))
    np.testing.assert_allclose(x.numpy(), rho * np.cos(theta), atol=1e-12)
    np.testing.assert_allclose(y.numpy(), rho * np.sin(theta), atol=1e-12)
    # A range rounding below |z| must not give NaN.
    bad = torch.zeros(1, 5, 1, 4, dtype=torch.float64)
    bad[0, 0], bad[0, 1] = 1.0, 1.0 + 1e-9
    assert torch.isfinite(torch.stack(point_xy(bad))).all()


def test_outputs_follow_the_contract_and_decode_the_raw_parameters(rng: np.random.Generator) -> None:
    torch.manual_seed(0)
    model = LaserNet(TINY).eval()
    with torch.no_grad():
        # Spread the head's outputs so the decoding sees non-trivial parameters.
        model.head.weight.normal_(0, 0.3)
    image = random_image(rng, b=2, h=4, w=16)
    with torch.no_grad():
        out = model(image)
        raw = model.forward_raw(image)
    c, k = 3, 3
    assert out.class_probs.shape == (2, c + 1, 4, 16)
    assert out.corners.shape == (2, c, k, 8, 4, 16)
    assert out.log_sigma.shape == out.mixture_weights.shape == (2, c, k, 4, 16)
    torch.testing.assert_close(out.class_probs.sum(1), torch.ones(2, 4, 16))
    torch.testing.assert_close(out.class_probs, torch.softmax(raw.class_logits, 1))
    # Mixture weights: a softmax over the K_c real planes, padding 0.
    torch.testing.assert_close(out.mixture_weights[:, 0].sum(1), torch.ones(2, 4, 16))
    torch.testing.assert_close(out.mixture_weights[:, 1:, 0], torch.ones(2, 2, 4, 16))
    assert torch.all(out.mixture_weights[:, 1:, 1:] == 0)
    assert torch.all(out.corners[:, 1:, 1:] == 0) and torch.all(out.log_sigma[:, 1:, 1:] == 0)
    # Every real plane's corners equal service.boxes.decode_relative of the raw parameters.
    params = raw.params.double().numpy()  # [B, C, K, 6, H, W]
    img = image.double()
    x, y = point_xy(img)
    xy = torch.stack([x, y], -1).numpy()[:, None, None]  # [B, 1, 1, H, W, 2]
    theta = img[:, 2].numpy()[:, None, None]
    p = np.moveaxis(params, 3, -1)  # [B, C, K, H, W, 6]
    expected = decode_relative(xy, theta, p[..., 0:2], p[..., 2:4], np.exp(p[..., 4:6]))
    got = np.moveaxis(out.corners.double().numpy(), 3, -1).reshape(*expected.shape)
    for cls, k_c in enumerate(TINY.components_per_class):
        np.testing.assert_allclose(got[:, cls, :k_c], expected[:, cls, :k_c], atol=2e-4)


@pytest.mark.parametrize("bias", [True, False])
@pytest.mark.parametrize(("c_in", "c_out", "width"), [(8, 4, 5), (3, 7, 1), (4, 4, 2)])
def test_upsample_as_conv_equals_conv_transpose(bias: bool, c_in: int, c_out: int, width: int) -> None:
    """The exported form of the width upsampling computes what the trained ConvTranspose2d does."""
    torch.manual_seed(c_in + c_out + width)
    up = torch.nn.ConvTranspose2d(c_in, c_out, kernel_size=(1, 2), stride=(1, 2), bias=bias)
    x = torch.randn(2, c_in, 3, width)
    with torch.no_grad():
        got = upsample_width_as_conv(x, up)
        assert got.shape == (2, c_out, 3, 2 * width)
        torch.testing.assert_close(got, up(x), atol=1e-5, rtol=1e-5)


def test_upsample_as_conv_rejects_other_transposed_convs() -> None:
    with pytest.raises(ValueError, match="kernel = stride"):
        upsample_width_as_conv(torch.zeros(1, 2, 1, 4), torch.nn.ConvTranspose2d(2, 2, (1, 3), stride=(1, 2)))


@pytest.mark.parametrize("shape", [(2, 4, 3, 5), (1, 3, 2, 4, 6), (0, 4, 3, 5), (2, 1, 3)])
def test_channel_softmax_equals_torch_softmax(shape: tuple[int, ...]) -> None:
    torch.manual_seed(len(shape))
    # Logits up to ±500: exp would overflow float32 without the subtracted maximum.
    logits = torch.randn(shape) * 200.0
    got = channel_softmax(logits)
    assert torch.isfinite(got).all()
    torch.testing.assert_close(got, torch.softmax(logits, dim=1))


def test_masked_cells_do_not_see_their_channels(rng: np.random.Generator) -> None:
    """Normalisation inside the model: an empty cell's (garbage) channels do not change any output."""
    torch.manual_seed(1)
    model = LaserNet(TINY).eval()
    image = random_image(rng, b=1)
    empty = image[:, 4] == 0
    assert empty.any()
    garbage = image.clone()
    garbage[:, :4] += torch.where(
        empty[:, None], torch.full_like(garbage[:, :4], 37.0), torch.zeros_like(garbage[:, :4])
    )
    with torch.no_grad():
        a, b = model.features(image), model.features(garbage)
    torch.testing.assert_close(a, b)


def test_keeps_rows_and_width_only_changes(rng: np.random.Generator) -> None:
    model = LaserNet(TINY).eval()
    with torch.no_grad():
        out = model(random_image(rng, b=1, h=3, w=8))
    assert out.class_probs.shape[-2:] == (3, 8)


def test_mean_only_ablation_has_no_sigma() -> None:
    config = LaserNetConfig(
        channels=(8, 8, 16), extraction_blocks=1, aggregation_blocks=1, predict_sigma=False
    )
    model = LaserNet(config)
    assert model.head.out_channels == TINY.num_classes + 1 + 7 * 5
    with torch.no_grad():
        out = model(torch.zeros(1, 5, 2, 8))
    assert torch.all(out.log_sigma == 0)


def test_unimodal_config_has_one_plane() -> None:
    config = LaserNetConfig(
        channels=(8, 8, 16), extraction_blocks=1, aggregation_blocks=1, components_per_class=(1, 1, 1)
    )
    with torch.no_grad():
        out = LaserNet(config)(torch.zeros(1, 5, 2, 8))
    assert out.corners.shape == (1, 3, 1, 8, 2, 8)
    assert torch.all(out.mixture_weights == 1)


def test_config_validation_and_dict_round_trip() -> None:
    assert LaserNetConfig.from_dict(TINY.to_dict()) == TINY
    assert LaserNetConfig.from_dict(json.loads(json.dumps(TINY.to_dict()))) == TINY
    with pytest.raises(ValueError, match="unknown"):
        LaserNetConfig.from_dict({**TINY.to_dict(), "depth": 3})
    with pytest.raises(ValueError, match="components_per_class"):
        LaserNetConfig(components_per_class=(3, 1))
    with pytest.raises(ValueError, match="channels"):
        LaserNetConfig(channels=(64, 64))


# The TorchScript exporter (dynamo=False) warns that it is legacy and about Slice folding: harmless.
@pytest.mark.filterwarnings("ignore::DeprecationWarning", "ignore:Constant folding:UserWarning")
def test_onnx_export_with_dynamic_batch_and_width(tmp_path, rng: np.random.Generator) -> None:
    onnx = pytest.importorskip("onnx", reason="the onnx package is not installed (pip install onnx)")
    model = LaserNet(TINY).eval()
    path = tmp_path / "tiny.onnx"
    names = ["class_probs", "corners", "log_sigma", "mixture_weights"]
    torch.onnx.export(
        model,
        (torch.zeros(1, 5, 4, 16),),
        str(path),
        input_names=["range_image"],
        output_names=names,
        dynamic_axes={"range_image": {0: "batch", 3: "width"}, **{n: {0: "batch"} for n in names}},
        dynamo=False,
    )
    graph = onnx.load(str(path))
    onnx.checker.check_model(graph)
    assert [o.name for o in graph.graph.output] == names
    assert "Atan" not in {node.op_type for node in graph.graph.node}
    ort = pytest.importorskip("onnxruntime", reason="onnxruntime is not installed")
    session = ort.InferenceSession(str(path), providers=["CPUExecutionProvider"])
    image = random_image(rng, b=2, h=4, w=24)
    got = session.run(None, {"range_image": image.numpy()})
    with torch.no_grad():
        expected = model(image)
    for a, b in zip(got, expected, strict=True):
        np.testing.assert_allclose(a, b.numpy(), atol=1e-4)


def test_checkpoint_round_trip(tmp_path, rng: np.random.Generator) -> None:
    from model_export.checkpoint import load_checkpoint, save_checkpoint
    from service.sensor import default_sensor_model

    torch.manual_seed(3)
    model = LaserNet(TINY)
    optimizer = torch.optim.Adam(model.parameters(), lr=1e-3)
    image = random_image(rng)
    # One training step so that BN statistics and the optimizer state are non-trivial.
    model.forward_raw(image).class_logits.square().mean().backward()
    optimizer.step()
    model.eval()
    sensor = default_sensor_model()
    path = tmp_path / "ckpt.pt"
    save_checkpoint(path, model, optimizer=optimizer, step=7, sensor=sensor, extra={"note": "x"})
    loaded, state = load_checkpoint(path)
    assert loaded.config == TINY and state.step == 7 and state.extra == {"note": "x"}
    assert state.sensor is not None and state.sensor.to_dict() == sensor.to_dict()
    fresh = torch.optim.Adam(loaded.parameters(), lr=1e-3)
    fresh.load_state_dict(state.optimizer)
    with torch.no_grad():
        for a, b in zip(model(image), loaded(image), strict=True):
            torch.testing.assert_close(a, b, rtol=0, atol=0)


def test_checkpoint_rejects_other_files(tmp_path) -> None:
    from model_export.checkpoint import load_checkpoint

    path = tmp_path / "other.pt"
    torch.save({"weights": torch.zeros(1)}, path)
    with pytest.raises(ValueError, match="not a LaserNet checkpoint"):
        load_checkpoint(path)


@pytest.mark.parametrize("edit", ["missing", "misshapen"])
def test_a_checkpoint_whose_weights_do_not_fit_its_config_is_a_value_error(tmp_path, edit: str) -> None:
    """load_state_dict's RuntimeError was a traceback from lasernet export."""
    from model_export.checkpoint import load_checkpoint, save_checkpoint

    path = tmp_path / "model.pt"
    save_checkpoint(path, LaserNet(TINY), step=1, sensor=None)
    payload = torch.load(path, weights_only=True)
    if edit == "missing":
        del payload["model"]["head.bias"]
    else:
        payload["model"]["head.bias"] = torch.zeros(3)
    torch.save(payload, path)
    with pytest.raises(ValueError, match=r"model\.pt: its weights do not fit its config \(.*head\.bias"):
        load_checkpoint(path)


@pytest.mark.parametrize(
    ("edit", "message"),
    [
        (lambda p: p.pop("config"), "the checkpoint has no 'config'"),
        (lambda p: p.pop("step"), "the checkpoint has no 'step'"),
        (lambda p: p.update(extra=None), "the checkpoint's 'extra' is a NoneType"),
        (lambda p: p.update(step="7"), "the checkpoint's 'step' is a str"),
        (
            lambda p: p["config"].update(stray=1),
            r"its network config does not read \(unknown LaserNetConfig keys",
        ),
    ],
)
def test_a_checkpoint_missing_a_part_is_a_value_error_naming_it(tmp_path, edit, message) -> None:
    """A payload of the format that lacks a key (or holds one of another type) was a KeyError or
    AttributeError traceback from lasernet export."""
    from model_export.checkpoint import load_checkpoint, save_checkpoint

    path = tmp_path / "model.pt"
    save_checkpoint(path, LaserNet(TINY), step=1, sensor=None)
    payload = torch.load(path, weights_only=True)
    edit(payload)
    torch.save(payload, path)
    with pytest.raises(ValueError, match=rf"model\.pt: {message}"):
        load_checkpoint(path)


def test_rejects_bad_input_shapes() -> None:
    model = LaserNet(TINY).eval()
    for shape in ((1, 5, 4, 18), (1, 4, 4, 16), (5, 4, 16)):
        with pytest.raises(ValueError, match="divisible by 4"):
            model(torch.zeros(shape))


def test_bf16_autocast_decodes_in_float32(rng: np.random.Generator) -> None:
    """Under bf16 autocast the convolutions run in bf16 but the decoding does not (±0.25 m at 60 m)."""
    model = LaserNet(TINY).eval()
    image = random_image(rng)
    with torch.no_grad(), torch.autocast("cpu", dtype=torch.bfloat16):
        raw = model.forward_raw(image)
    assert raw.corners.dtype == torch.float32
    img = image.double()
    x, y = point_xy(img)
    p = raw.params.double()
    expected = decode_relative_torch(
        torch.stack([x, y], -1)[:, None, None],
        img[:, 2][:, None, None],
        torch.stack([p[:, :, :, 0], p[:, :, :, 1]], -1),
        torch.stack([p[:, :, :, 2], p[:, :, :, 3]], -1),
        torch.exp(torch.stack([p[:, :, :, 4], p[:, :, :, 5]], -1)),
    )  # [B, C, K, H, W, 4, 2]
    got = raw.corners.double().movedim(3, -1).unflatten(-1, (4, 2))
    torch.testing.assert_close(got[:, 0], expected[:, 0], atol=1e-4, rtol=0)
