import functools

import chex
import jax
import jax.numpy as jnp
import numpy as np
import pytest

from distillpose_jax.models import (
    DistilledModel,
    LayerwiseModel,
    StageEncoder,
    count_params,
    distill_variables,
    max_pool_3x3_s2,
    normalize_images,
)


def images(n, size=32, seed=0):
    return jax.random.randint(jax.random.key(seed), (n, size, size, 3), 0, 256).astype(jnp.uint8)


def test_distilled_parameter_count_matches_paper():
    x = images(2)
    v = jax.eval_shape(lambda: DistilledModel().init(jax.random.key(0), x, x))
    assert count_params(v["params"]) == 248_903  # encoder 231,488 + P1 17,415
    assert count_params(v["params"]["encoder"]) == 231_488
    vl = jax.eval_shape(lambda: LayerwiseModel().init(jax.random.key(0), x, x))
    assert count_params(vl["params"]["encoder"]) == 21_284_672  # torchvision resnet34 without fc


@pytest.mark.parametrize("stages", [1, 2, 3, 4])
def test_encoder_feature_shapes_and_finiteness(stages):
    x = images(3, 64)
    enc = StageEncoder(stages)
    v = enc.init(jax.random.key(0), x)
    feats = enc.apply(v, x)
    chex.assert_shape(feats, [(3, w) for w in (64, 128, 256, 512)[:stages]])
    chex.assert_tree_all_finite(feats)
    # Only the stages asked for are built.
    assert sorted({k.split("_")[0] for k in v["params"] if k.startswith("layer")}) == [f"layer{s}" for s in range(1, stages + 1)]


def test_stem_spatial_sizes_match_torchvision():
    # 224 -> conv1 112 -> maxpool 56 (torchvision), which 'SAME' padding would also give but asymmetrically.
    x = jnp.zeros((1, 112, 112, 8))
    assert max_pool_3x3_s2(x).shape == (1, 56, 56, 8)
    # On a ReLU output (>= 0, zeros included) the zero padding gives torchvision's -inf-padded maximum.
    x = jax.nn.relu(jax.random.normal(jax.random.key(3), (2, 7, 6, 3)))
    ref = np.pad(np.asarray(x), ((0, 0), (1, 1), (1, 1), (0, 0)), constant_values=-np.inf)
    ref = np.stack([np.stack([ref[:, 2 * i : 2 * i + 3, 2 * j : 2 * j + 3].max((1, 2)) for j in range(3)], 1)
                    for i in range(4)], 1)
    np.testing.assert_array_equal(np.asarray(max_pool_3x3_s2(x)), ref)


def test_layerwise_and_distilled_outputs():
    x, y = images(2, 32, 1), images(2, 32, 2)
    # Shortened stages (configs/tiny.py's setting; the parameter count test above is ResNet34's): two blocks in
    # stage 1, so distilling keeps every block of it. Jitted: op by op compiles each op for each shape, which
    # takes longer than one program; on one pair, as test_steps.py's init (the variables' shapes do not depend on
    # the batch)
    m, d = LayerwiseModel(stage_blocks=(2, 1, 1, 1)), DistilledModel(aux="PF", stage_blocks=(2, 1, 1, 1))
    v = jax.jit(m.init)(jax.random.key(0), x[:1], y[:1])
    assert sorted(k for k in v["params"]["encoder"] if k.startswith("layer")) == ["layer1_0", "layer1_1", "layer2_0",
                                                                                "layer3_0", "layer4_0"]
    out, upd = jax.jit(functools.partial(m.apply, train=True, mutable=["batch_stats"]))(v, x, y)
    assert len(out["poses"]) == 4
    for t, q in out["poses"]:
        chex.assert_shape([t, q], [(2, 3), (2, 4)])
        np.testing.assert_allclose(np.linalg.norm(q, axis=-1), 1.0, rtol=1e-5)
    # Training mode changed the running statistics.
    assert not np.allclose(upd["batch_stats"]["encoder"]["bn1"]["mean"], v["batch_stats"]["encoder"]["bn1"]["mean"])

    dv = distill_variables(v, jax.jit(d.init)(jax.random.key(1), x, y))
    np.testing.assert_array_equal(dv["params"]["P1"]["hidden"]["kernel"], v["params"]["P1"]["hidden"]["kernel"])
    assert "PF" in dv["params"] and "layer2_0" not in dv["params"]["encoder"] and "layer1_1" in dv["params"]["encoder"]
    dout = jax.jit(d.apply)(dv, x, y)
    chex.assert_shape(dout["aux"], (2, 2))
    # The distilled model computes exactly the layerwise model's stage-1 path in eval mode.
    full = jax.jit(m.apply)(v, x, y)
    np.testing.assert_allclose(dout["features_q"], full["features_q"][0], rtol=1e-5, atol=1e-5)
    np.testing.assert_allclose(dout["pose"][0], full["poses"][0][0], rtol=1e-5, atol=1e-5)


def test_batchnorm_statistics_cover_both_images():
    # In training mode the pair is one batch: changing the database image changes the query's features.
    x, y, z = images(2, 32, 1), images(2, 32, 2), images(2, 32, 3)
    m = DistilledModel()
    v = m.init(jax.random.key(0), x, y)
    f1 = m.apply(v, x, y, train=True, mutable=["batch_stats"])[0]["features_q"]
    f2 = m.apply(v, z, y, train=True, mutable=["batch_stats"])[0]["features_q"]
    assert not np.allclose(f1, f2)
    e1 = m.apply(v, x, y)["features_q"]
    e2 = m.apply(v, z, y)["features_q"]
    np.testing.assert_allclose(e1, e2, rtol=1e-6)  # eval mode: independent


def test_normalisation_is_imagenet():
    px = jnp.array([[[[124, 116, 104]]]], jnp.uint8)
    np.testing.assert_allclose(normalize_images(px)[0, 0, 0], [(124 / 255 - 0.485) / 0.229, (116 / 255 - 0.456) / 0.224,
                                                                (104 / 255 - 0.406) / 0.225], atol=1e-6)


def test_bad_aux_head_name():
    x = images(1)
    with pytest.raises(ValueError, match="unknown auxiliary loss .XX.; choose one of PA, PF, EA, EF, ATL, FTL"):
        DistilledModel(aux="XX").init(jax.random.key(0), x, x)
