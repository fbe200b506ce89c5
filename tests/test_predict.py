"""Predictor: restore == in-memory model, F mapped back to the original pixels, one compile, bad inputs."""

from __future__ import annotations

import jax
import ml_collections
import numpy as np
import pytest

from conftest import make_tiny_config
from fmat_jax.checkpoint import CheckpointStore, restore_for_inference
from fmat_jax.data.examples import load_native, roll_image
from fmat_jax.data.npgeom import fundamental_from_pose_np, sampson_sq_np, symmetric_epipolar_sq, transform_points_np
from fmat_jax.data.sources import load_splits
from fmat_jax.data.synthetic import pair_geometry
from fmat_jax.inference import SUBPIX_DEFAULTS, InferenceOptions
from fmat_jax.models import build_model
from fmat_jax.predict import Predictor, gray_image, load_predictor, preprocess_image


@pytest.fixture(scope="module")
def trained_run(tiny_trained_run):
    """The suite's tiny training run (conftest's ``tiny_trained_run``: 2 steps)."""
    return tiny_trained_run


@pytest.fixture(scope="module")
def test_pair(trained_run):
    _, c = trained_run
    return load_native(load_splits(c.data)["test"][0])


@pytest.fixture(scope="module")
def predictor(trained_run):
    """The restored run, shared: only batch-1 ``predict`` calls here, so one compiled shape."""
    return load_predictor(trained_run[0])


@pytest.fixture(scope="module")
def reference_apply(trained_run):
    """The in-memory model's apply, jitted on its own (not the predictor's function)."""
    return jax.jit(build_model(trained_run[1].model).apply)


def _save_checkpoint(directory, params, config_dict):
    store = CheckpointStore(directory / "checkpoints", max_to_keep=1)
    store.save(0, {"params": params}, metadata={"config": config_dict})
    store.close()


def _inputs(predictor, img1, img2):
    x1, S1 = preprocess_image(img1, predictor.image_size)
    x2, S2 = preprocess_image(img2, predictor.image_size)
    return {"image1": x1[None], "image2": x2[None]}, S1, S2


def test_restored_predictor_matches_the_in_memory_model(trained_run, predictor, reference_apply, test_pair):
    workdir, _ = trained_run
    params, meta = restore_for_inference(workdir)
    config = ml_collections.ConfigDict(meta["config"])
    assert predictor.step == meta["step"] == 2
    assert predictor.image_size == tuple(config.data.image_size)
    assert predictor.config.to_dict() == config.to_dict()
    img1, img2 = test_pair["image1"], test_pair["image2"]
    inputs, S1, S2 = _inputs(predictor, img1, img2)
    F_ref = np.asarray(reference_apply({"params": params}, inputs)["F"][0], np.float64)
    np.testing.assert_allclose(predictor.forward(inputs)["F"][0], F_ref, rtol=1e-5, atol=1e-7)
    F = predictor.predict(img1, img2)
    expected = S2.T @ F_ref @ S1
    expected /= np.abs(expected).max()
    np.testing.assert_allclose(F, expected, rtol=1e-5, atol=1e-7)
    assert F.shape == (3, 3) and F.dtype == np.float64 and np.isclose(np.abs(F).max(), 1.0)


def test_save_then_load_restores_the_in_memory_parameters(tmp_path, trained_run, reference_apply, test_pair):
    _, c = trained_run
    trained, _ = restore_for_inference(trained_run[0])
    # in-memory parameters that no checkpoint holds yet: the trained ones, perturbed
    rng = np.random.default_rng(0)
    params = jax.tree.map(lambda x: np.asarray(x) + 0.01 * rng.standard_normal(np.shape(x)).astype(np.float32),
                          jax.device_get(trained))
    _save_checkpoint(tmp_path, params, c.to_dict())
    restored = load_predictor(tmp_path)
    for a, b in zip(jax.tree.leaves(params), jax.tree.leaves(jax.device_get(restored.params))):
        np.testing.assert_array_equal(a, np.asarray(b))
    inputs, _, _ = _inputs(restored, test_pair["image1"], test_pair["image2"])
    np.testing.assert_allclose(restored.forward(inputs)["F"], reference_apply({"params": params}, inputs)["F"],
                               rtol=1e-5, atol=1e-7)


def _gt_pair(scale1, scale2, n=60, seed=0):
    """Exact correspondences of synthetic pair 3, camera 1 at ``scale1`` and camera 2 at ``scale2``.

    Built from the renderer's cameras (its own resize convention for K), independently of the
    predictor's resize maps: 3-D points in front of camera 1, projected into both images.
    """
    g1 = pair_geometry("kitti_stereo", 0, 3, image_scale=scale1)
    g2 = pair_geometry("kitti_stereo", 0, 3, image_scale=scale2)
    K1, K2, R, t = g1["K1"], g2["K2"], g1["R"], g1["t"]
    rng = np.random.default_rng(seed)
    W1, H1 = g1["size"]
    W2, H2 = g2["size"]
    uv = rng.uniform([0, 0], [W1 - 1, H1 - 1], size=(4 * n, 2))
    z = rng.uniform(5.0, 60.0, size=(4 * n, 1))
    X1 = z * (np.c_[uv, np.ones(4 * n)] @ np.linalg.inv(K1).T)
    x2 = (X1 @ R.T + t) @ K2.T
    p2 = x2[:, :2] / x2[:, 2:]
    ok = (x2[:, 2] > 0) & (p2[:, 0] >= 0) & (p2[:, 0] <= W2 - 1) & (p2[:, 1] >= 0) & (p2[:, 1] <= H2 - 1)
    F = fundamental_from_pose_np(K1, K2, R, t, normalize="maxabs")
    return uv[ok][:n], p2[ok][:n], F, (W1, H1), (W2, H2)


def _image(size, kind, seed):
    W, H = size
    gray = np.random.default_rng(seed).integers(0, 256, size=(H, W), dtype=np.uint8)
    colour = np.repeat(gray[:, :, None], 3, axis=2)  # BGR with equal channels: the same gray image
    return {"gray_uint8": gray, "colour_uint8": colour, "gray_float": gray / 255.0,
            "colour_float": colour.astype(np.float32) / 255.0}[kind]


@pytest.mark.parametrize("scales", [(0.2, 0.2), (0.3, 0.15)])
@pytest.mark.parametrize("kind", ["gray_uint8", "colour_uint8", "gray_float", "colour_float"])
def test_predict_returns_F_in_the_original_pixels(tiny_cache, scales, kind):
    c = make_tiny_config(tiny_cache)
    # The model input frame is the renderer's own frame at scale 0.1 (124x38): a network that
    # returns the exact F of that frame must give, after predict's mapping back, an F that the
    # exact correspondences of the original images satisfy.
    g_in = pair_geometry("kitti_stereo", 0, 3, image_scale=0.1)
    W_in, H_in = g_in["size"]
    cfg = ml_collections.ConfigDict(c.to_dict())
    cfg.data.image_size = (H_in, W_in)
    predictor = Predictor(None, cfg)
    seen = []

    def fake_forward(inputs):
        seen.append(inputs)
        return {"F": np.asarray(g_in["F"], np.float32)[None]}

    predictor.forward = fake_forward
    p1, p2, F_gt, size1, size2 = _gt_pair(*scales)
    assert len(p1) >= 30
    F = predictor.predict(_image(size1, kind, 1), _image(size2, kind, 2))
    assert np.max(symmetric_epipolar_sq(F, p1, p2)) < 1e-3  # px²; a half-pixel slip gives > 0.1
    assert np.max(symmetric_epipolar_sq(F_gt, p1, p2)) < 1e-8
    np.testing.assert_allclose(F * np.sign(np.sum(F * F_gt)), F_gt, atol=1e-5)
    x = seen[0]["image1"]
    assert x.shape == (1, H_in, W_in) and x.dtype == np.float32 and 0.0 <= x.min() and x.max() <= 1.0
    # every image kind becomes the same network input
    ref, _ = preprocess_image(_image(size1, "gray_uint8", 1), (H_in, W_in))
    np.testing.assert_allclose(x[0], ref, atol=1e-6)


def test_compiles_once_whatever_the_image_sizes(predictor):
    rng = np.random.default_rng(0)
    for (h1, w1), (h2, w2) in [((75, 248), (75, 248)), ((60, 200), (90, 120)), ((33, 97), (120, 40))]:
        F = predictor.predict(rng.integers(0, 256, (h1, w1), dtype=np.uint8),
                              rng.random((h2, w2, 3)).astype(np.float32))
        assert F.shape == (3, 3)
    assert predictor.compiled_sizes() == 1


def test_compiled_sizes_counts_the_input_shapes_as_the_jit_cache_does(trained_run, test_pair):
    fresh = load_predictor(trained_run[0])
    assert fresh.compiled_sizes() == 0
    img1, img2 = test_pair["image1"], test_pair["image2"]
    fresh.predict(img1, img2)
    fresh.predict_batch([img1, img2], [img2, img1])  # batch 2: another shape
    fresh.predict(img2, img1)
    assert fresh.compiled_sizes() == 2 == fresh._forward._cache_size()


def test_missing_path_raises_file_not_found(tmp_path):
    with pytest.raises(FileNotFoundError, match="does not exist"):
        load_predictor(tmp_path / "nope")


def test_folder_without_checkpoint_raises_value_error(tmp_path):
    (tmp_path / "some_file.txt").write_text("x")
    with pytest.raises(ValueError, match="not a checkpoint"):
        load_predictor(tmp_path)
    with pytest.raises(ValueError, match="expected a directory"):
        load_predictor(tmp_path / "some_file.txt")


def test_checkpoint_that_does_not_fit_the_config_raises(tmp_path, trained_run):
    workdir, c = trained_run
    params, _ = restore_for_inference(workdir)
    wrong = c.to_dict()
    wrong["model"]["encoder_channels"] = [4, 8, 8]
    _save_checkpoint(tmp_path, params, wrong)
    with pytest.raises(ValueError, match="do not fit the model"):
        load_predictor(tmp_path)


def test_checkpoint_without_config_raises(tmp_path, trained_run):
    workdir, _ = trained_run
    params, _ = restore_for_inference(workdir)
    store = CheckpointStore(tmp_path / "checkpoints", max_to_keep=1)
    store.save(0, {"params": params})
    store.close()
    with pytest.raises(ValueError, match="no 'config'"):
        load_predictor(tmp_path)


@pytest.mark.parametrize(
    "img,match",
    [
        (np.zeros(10, np.uint8), "expected an image"),
        (np.zeros((4, 5, 6, 3), np.uint8), "expected an image"),
        (np.zeros((8, 8, 2), np.uint8), "expected an image"),
        (np.zeros((0, 10), np.uint8), "empty image"),
        (np.zeros((10, 0, 3), np.uint8), "empty image"),
        (np.full((8, 8), 200.0), r"in \[0, 1\]"),
        (np.full((8, 8), np.nan, np.float32), "finite"),
        (np.zeros((8, 8), np.int64), "dtype"),
    ],
)
def test_bad_images_raise_value_error(tiny_cache, img, match):
    predictor = Predictor(None, make_tiny_config(tiny_cache))  # fails before the network runs
    good = np.zeros((16, 16), np.uint8)
    with pytest.raises(ValueError, match=match):
        predictor.predict(img, good)
    with pytest.raises(ValueError, match="img2"):
        predictor.predict(good, img)


def test_w8pt_model_runs_at_another_input_size(trained_run, test_pair):
    """A size-free model at 2x its training size: same parameters, the network sees the larger input."""
    workdir, c = trained_run
    H, W = (int(v) for v in c.data.image_size)
    big = load_predictor(workdir, image_size=f"{2 * H}x{2 * W}")
    assert big.image_size == (2 * H, 2 * W)
    F = big.predict(test_pair["image1"], test_pair["image2"])
    assert F.shape == (3, 3) and np.all(np.isfinite(F)) and np.isclose(np.abs(F).max(), 1.0)
    out = big.predict_with_matches(test_pair["image1"], test_pair["image2"])
    assert out["pts1"].shape[0] == (2 * H // 8) * (2 * W // 8)  # one keypoint per 8x8 cell of the larger grid
    same = load_predictor(workdir, image_size=(H, W))
    np.testing.assert_allclose(same.predict(test_pair["image1"], test_pair["image2"]),
                               load_predictor(workdir).predict(test_pair["image1"], test_pair["image2"]))


@pytest.mark.parametrize("size, match", [("64x100", "multiples of 8"), ("big", "expected"), ((0, 64), "positive"),
                                         ((8, 8, 8), "expected")])
def test_bad_image_size_raises(trained_run, size, match):
    with pytest.raises(ValueError, match=match):
        load_predictor(trained_run[0], image_size=size)


def _fc_head_checkpoint(directory, cache):
    """An untrained tiny E2E with the fc head, saved as a checkpoint in ``directory``."""
    from fmat_jax.models import init_params, tiny_model_config

    c = make_tiny_config(cache)
    c.model = tiny_model_config("e2e", head="fc")
    params = init_params(build_model(c.model), jax.random.PRNGKey(0), tuple(c.data.image_size))
    _save_checkpoint(directory, params, c.to_dict())


def test_fc_head_cannot_change_its_input_size(tmp_path, tiny_cache):
    _fc_head_checkpoint(tmp_path, tiny_cache)
    load_predictor(tmp_path)  # its own size: fine
    with pytest.raises(ValueError, match="cannot run at image_size.*trained at"):
        load_predictor(tmp_path, image_size=(64, 192))


def test_overrides_switch_on_the_consensus_head(trained_run, test_pair):
    """The parameter-free head fields can change after training; the result is the geometry function's."""
    from fmat_jax import geometry

    workdir, c = trained_run
    cons = load_predictor(workdir, overrides={"consensus_hypotheses": 16, "consensus_top": 2,
                                              "consensus_refine_iters": 1, "consensus_threshold_px": 3.0})
    assert cons.config.model.consensus_hypotheses == 16 and cons.model.consensus_hypotheses == 16
    out = cons.forward(_inputs(cons, test_pair["image1"], test_pair["image2"])[0])
    F_ref, w_ref = geometry.consensus_eight_point(out["pts1"][0], out["pts2"][0], out["weights"][0],
                                                  jax.random.fold_in(jax.random.PRNGKey(0), 0), hypotheses=16,
                                                  threshold=3.0, top=2, refine_iters=1)
    np.testing.assert_allclose(out["F"][0], np.asarray(F_ref), atol=1e-5)
    # float32, jitted inside the network vs eagerly here: a few ulp apart after the SVDs (1.2e-5 on
    # an AMD EPYC); a different head or key would differ by O(1)
    np.testing.assert_allclose(out["weights_final"][0], np.asarray(w_ref), rtol=1e-4, atol=1e-5)
    plain = load_predictor(workdir)
    assert plain.config.model.get("consensus_hypotheses", 0) == 0  # the saved config is untouched


def test_coarse_readout_override_runs_the_peak_read_out(trained_run, test_pair):
    """``coarse_readout=peak`` changes the model the predictor runs (not its parameters): its coarse
    matches are models.e2e.peak_soft_argmax of the same logits, the saved config keeps the expectation."""
    from fmat_jax.models import e2e

    workdir, _ = trained_run
    plain, peak = load_predictor(workdir), load_predictor(workdir, overrides={"coarse_readout": "peak"})
    assert peak.model.coarse_readout == "peak" and plain.config.model.get("coarse_readout", "expectation") == \
        "expectation"
    inputs = _inputs(peak, test_pair["image1"], test_pair["image2"])[0]
    a, b = plain.forward(inputs), peak.forward(inputs)
    np.testing.assert_allclose(a["match_logits"], b["match_logits"], rtol=1e-5, atol=1e-5)
    want = e2e.peak_soft_argmax(jax.numpy.asarray(b["match_logits"]), b["cell_pos"],
                                peak.image_size[1] // e2e.CELL)
    np.testing.assert_allclose(b["pts2_coarse"], np.asarray(want), rtol=1e-5, atol=1e-3)
    assert np.isfinite(peak.predict(test_pair["image1"], test_pair["image2"])).all()


def test_guided_pass_runs_the_network_twice_guided_by_its_first_estimate(trained_run, test_pair, monkeypatch):
    """``guide_band_px``: the predictor runs the network, maps its estimate to the model input as the
    second pass's ``guide_F`` (``S2⁻ᵀ F S1⁻¹``), and returns the second pass's estimate; a band wider than
    the image gives the plain estimate; two compiled input shapes, ``passes == 2``."""
    workdir, _ = trained_run
    img1, img2 = test_pair["image1"], test_pair["image2"]
    plain = load_predictor(workdir)
    wide, tight = (load_predictor(workdir, overrides={"guide_band_px": v}) for v in (1e6, 4.0))
    assert (plain.passes, wide.passes) == (1, 2) and wide.guided and not plain.guided
    np.testing.assert_allclose(wide.predict(img1, img2), plain.predict(img1, img2), rtol=1e-4, atol=1e-6)
    assert wide.compiled_sizes() == 2
    seen = []
    forward = tight.forward
    monkeypatch.setattr(tight, "forward", lambda inputs: seen.append(inputs) or forward(inputs))
    res = tight.predict_with_matches(img1, img2)
    assert len(seen) == 2 and "guide_F" not in seen[0]
    _, S1, S2 = _inputs(tight, img1, img2)
    first = plain.predict(img1, img2)
    want = np.linalg.inv(S2).T @ first @ np.linalg.inv(S1)
    got = seen[1]["guide_F"][0]
    np.testing.assert_allclose(got / got.flat[np.argmax(np.abs(got))], want / want.flat[np.argmax(np.abs(want))],
                               rtol=1e-4, atol=1e-6)
    assert np.isfinite(res["F"]).all() and res["pts2"].shape == res["pts1"].shape
    second = forward(seen[1])
    np.testing.assert_allclose(res["F"], plain.to_original(second["F"][0], S1, S2), rtol=1e-5, atol=1e-8)


def test_overrides_as_inference_options(trained_run, test_pair, tiny_cache):
    """``load_predictor`` and ``Predictor`` take an ``InferenceOptions`` as well as a dict: the same
    network, the same estimates; ``predictor.options`` runs the same again; the caller's config is kept."""
    workdir, c = trained_run
    img1, img2 = test_pair["image1"], test_pair["image2"]
    head = {"consensus_hypotheses": 16, "consensus_top": 2, "consensus_refine_iters": 1, "consensus_threshold_px": 3}
    sub = {**head, "subpix_radius": 4, "subpix_min_score": -1.0, "subpix_min_matches": 8}
    by_dict = load_predictor(workdir, overrides=sub)
    by_options = load_predictor(workdir, overrides=InferenceOptions.from_overrides(sub))
    assert by_dict.overrides == sub and by_dict.options == by_options.options
    assert by_options.overrides == {**sub, "consensus_threshold_px": 3.0}
    assert by_options.model.consensus_hypotheses == 16 and by_options.config.model.consensus_threshold_px == 3.0
    F = by_dict.predict(img1, img2)
    np.testing.assert_array_equal(by_options.predict(img1, img2), F)
    np.testing.assert_array_equal(load_predictor(workdir, overrides=by_dict.options).predict(img1, img2), F)
    cfg = make_tiny_config(tiny_cache)
    direct = Predictor(None, cfg, overrides=InferenceOptions(consensus_hypotheses=16))
    assert direct.config.model.consensus_hypotheses == 16 and cfg.model.get("consensus_hypotheses", 0) == 0
    with pytest.raises(ValueError, match="^here: subpix_search: expected an integer >= 1"):
        Predictor(None, cfg, overrides={"subpix_search": 0}, where="here")


def test_consensus_seed_override_and_checkpoints_without_it(trained_run, test_pair):
    """``consensus_seed`` is an inference field (the head's draw); a checkpoint whose saved config
    predates the field runs with seed 0, with and without the refinement."""
    from fmat_jax import geometry
    from fmat_jax.models import build_model

    workdir, _ = trained_run
    img1, img2 = test_pair["image1"], test_pair["image2"]
    head = {"consensus_hypotheses": 16, "consensus_top": 2, "consensus_refine_iters": 1, "consensus_threshold_px": 3.0}
    seeded = load_predictor(workdir, overrides={**head, "consensus_seed": 1})
    assert seeded.model.consensus_seed == 1
    out = seeded.forward(_inputs(seeded, img1, img2)[0])
    F_ref, _ = geometry.consensus_eight_point(out["pts1"][0], out["pts2"][0], out["weights"][0],
                                             jax.random.fold_in(jax.random.PRNGKey(1), 0), hypotheses=16,
                                             threshold=3.0, top=2, refine_iters=1)
    np.testing.assert_allclose(out["F"][0], np.asarray(F_ref), atol=1e-5)
    sub = {**head, "subpix_radius": 4, "subpix_search": 3, "subpix_min_score": -1.0, "subpix_min_matches": 8}
    for overrides in (head, sub):
        ref = load_predictor(workdir, overrides=overrides)
        old = load_predictor(workdir, overrides=overrides)
        del old.config.model["consensus_seed"]  # as saved before the field existed (not traced yet)
        old.model = build_model(old.config.model)
        assert old.model.consensus_seed == 0
        np.testing.assert_allclose(old.predict(img1, img2), ref.predict(img1, img2), atol=1e-6)


@pytest.mark.parametrize("overrides, match", [({"pointcn_blocks": 3}, "cannot be changed after training"),
                                              ({"head": "fc"}, "cannot be changed after training")])
def test_overrides_of_trained_fields_raise(trained_run, overrides, match):
    with pytest.raises(ValueError, match=match):
        load_predictor(trained_run[0], overrides=overrides)


def test_parse_overrides():
    from fmat_jax.inference import parse_overrides

    assert parse_overrides("consensus_hypotheses=512&consensus_threshold_px=2.5&rank2=false") == {
        "consensus_hypotheses": 512, "consensus_threshold_px": 2.5, "rank2": False}
    assert parse_overrides("subpix_radius=5&subpix_min_score=0.7") == {"subpix_radius": 5, "subpix_min_score": 0.7}
    assert parse_overrides("") == {}
    with pytest.raises(ValueError, match="entry X: expected 'field=value'"):
        parse_overrides("consensus_hypotheses", "entry X")
    with pytest.raises(ValueError, match="'encoder_channels' cannot be changed after training"):
        parse_overrides("encoder_channels=3")
    with pytest.raises(ValueError, match="is not a number or true/false"):
        parse_overrides("reweight_sigma=small")


def made_up_network_outputs(predictor, pair, sparse):
    """A forward pass's outputs for ``pair`` (a ``load_native`` dict) made up from its GT correspondences,
    image 2's side 1-2 px off: ``(S1, S2, q1, truth, guess, w_net, out)``, points in the images' pixels,
    ``out`` in the model input's; ``sparse``: 60% of the weights are zero, as PointCN's are."""
    _, S1 = preprocess_image(pair["image1"], predictor.image_size)
    _, S2 = preprocess_image(pair["image2"], predictor.image_size)
    q1, truth = np.float64(pair["points1"]), np.float64(pair["points2"])
    guess = truth + np.random.default_rng(0).uniform(-1.5, 1.5, truth.shape)
    n = len(q1)
    rng = np.random.default_rng(1)
    w_net = np.float32(rng.uniform(0.2, 1.0, n) * (rng.uniform(size=n) > 0.6 if sparse else 1.0))
    out = {"pts1": transform_points_np(S1, q1)[None], "pts2": transform_points_np(S2, guess)[None],
           "weights": w_net[None], "weights_final": w_net[None], "F": np.eye(3)[None]}
    return S1, S2, q1, truth, guess, w_net, out


@pytest.mark.parametrize("head, sparse, levels", [
    ({}, False, -1), ({}, True, -1), ({}, True, 1),
    ({"consensus_hypotheses": 16, "consensus_top": 2, "consensus_refine_iters": 1}, True, -1)])
def test_subpix_refines_the_matches_in_the_original_pixels(trained_run, test_pair, head, sparse, levels):
    """``subpix_radius > 0``: the matches, mapped to the images' pixels, are refined there and the F head
    runs again on them with the PointCN weights times the gate (its MSAC threshold times the resize).
    The network outputs are made up here (a 2-step model's matches are too poor to refine): the
    pair's GT correspondences with image 2's side 1-2 px off, which the refinement must bring back.
    ``sparse``: 60% of the weights are zero, as PointCN's are; only the weighted matches are then
    refined, and the result must equal refining all of them. ``levels``: ``subpix_levels`` (-1:
    from the resize, :func:`fmat_jax.subpixel.pyramid_levels`)."""
    from fmat_jax import subpixel
    from fmat_jax.models import w8pt_head

    workdir, _ = trained_run
    sub = load_predictor(workdir, overrides={**head, "subpix_radius": 4, "subpix_search": 3, "subpix_min_score": 0.5,
                                             "subpix_min_matches": 8, "subpix_levels": levels})
    assert {k: getattr(sub.options, k) for k in SUBPIX_DEFAULTS} == {
        "subpix_radius": 4, "subpix_search": 3, "subpix_min_score": 0.5, "subpix_min_matches": 8,
        "subpix_levels": levels, "subpix_threshold_px": 0.0, "subpix_min_sv_ratio": 0.0, "subpix_refiner": ""}
    img1, img2 = test_pair["image1"], test_pair["image2"]
    S1, S2, q1, truth, guess, w_net, out = made_up_network_outputs(sub, test_pair, sparse)
    got = sub.estimate(out, 0, S1, S2, img1, img2)
    np.testing.assert_allclose(got["pts1"], q1, atol=1e-3)
    valid = got["weights"] > 0
    assert not np.any(valid & (w_net == 0))
    assert 8 <= valid.sum() and valid.sum() > 0.5 * np.count_nonzero(w_net), valid.sum()  # most pass: no fallback
    err, err0 = (np.linalg.norm(p - truth, axis=1)[valid] for p in (got["pts2"], guess))
    assert np.median(err) < 0.25 < np.median(err0), (np.median(err), np.median(err0))
    # the same as the pieces by hand: refine_matches, match_gate, the model's head fields in image pixels
    p1_in = np.float32(transform_points_np(np.linalg.inv(S1), out["pts1"][0]))
    p2_in = np.float32(transform_points_np(np.linalg.inv(S2), out["pts2"][0]))
    g1, g2 = np.float32(img1) / 255, np.float32(img2) / 255
    scale = min(np.sqrt(abs(np.linalg.det(np.linalg.inv(S)[:2, :2]))) for S in (S1, S2))
    lv = levels if levels >= 0 else subpixel.pyramid_levels(scale)
    p2r, score, ok = jax.jit(lambda *a: subpixel.refine_matches_pyramid(*a, levels=lv, radius=4, search=3))(
        g1, g2, p1_in, p2_in)
    w = w_net * np.asarray(subpixel.match_gate(score, ok, 0.5))
    weighted = w_net > 0  # refined; the others keep the network's position
    np.testing.assert_allclose(got["pts2"][weighted], np.float64(p2r)[weighted], atol=1e-4)
    np.testing.assert_allclose(got["pts2"][~weighted], np.float64(p2_in)[~weighted], atol=1e-4)
    np.testing.assert_allclose(got["weights"], w, atol=1e-6)
    fields = {k: sub.config.model[k] for k in w8pt_head.W8PT_HEAD_FIELDS}
    fields["consensus_threshold_px"] *= float(np.sqrt(abs(np.linalg.det(np.linalg.inv(S2)[:2, :2]))))
    F_ref = np.float64(w8pt_head.weighted_eight_point_head(p1_in[None], p2r[None], w[None], width=img1.shape[1],
                                                        height=img1.shape[0], **fields)[0][0])
    F_ref /= np.abs(F_ref).max()
    assert min(np.abs(got["F"] - F_ref).max(), np.abs(got["F"] + F_ref).max()) < 1e-3
    # the network path: predict and predict_with_matches agree
    np.testing.assert_allclose(sub.predict(img1, img2), sub.predict_with_matches(img1, img2)["F"])


def test_subpix_threshold_px_is_the_heads_threshold_in_image_pixels(trained_run, test_pair, monkeypatch):
    """The F head on the refined matches scores them at ``subpix_threshold_px`` image pixels when it
    is set, else at the model's ``consensus_threshold_px`` times the resize (spied on at trace time:
    a near-tie between hypotheses makes F itself too fragile to compare across thresholds)."""
    from fmat_jax import subpixel

    workdir, _ = trained_run
    img1, img2 = test_pair["image1"], test_pair["image2"]
    seen = []
    head = subpixel.w8pt_head.weighted_eight_point_head
    subpixel.refine_and_fit.clear_cache()  # traced afresh here, whatever ran before

    def spy(*args, **kwargs):
        seen.append(kwargs["consensus_threshold_px"])
        return head(*args, **kwargs)

    monkeypatch.setattr(subpixel.w8pt_head, "weighted_eight_point_head", spy)
    cons = {"consensus_hypotheses": 64, "consensus_top": 4, "consensus_refine_iters": 2, "subpix_radius": 4,
            "subpix_search": 3, "subpix_min_score": -1.0, "subpix_min_matches": 8}
    base = load_predictor(workdir, overrides=cons)
    _, S2 = preprocess_image(img2, base.image_size)
    scale = float(np.sqrt(abs(np.linalg.det(np.linalg.inv(S2)[:2, :2]))))
    assert np.count_nonzero(base.predict_with_matches(img1, img2)["weights"]) >= 8  # refined, no fallback
    # the network's own head calls (at the model input, traced first) and then the refined matches' head
    assert seen[-1] == pytest.approx(base.config.model.consensus_threshold_px * scale)
    seen.clear()
    load_predictor(workdir, overrides={**cons, "subpix_threshold_px": 0.75}).predict(img1, img2)
    assert seen[-1] == 0.75 and all(v == base.config.model.consensus_threshold_px for v in seen[:-1])


def test_subpix_keeps_the_network_estimate_when_too_few_matches_pass(trained_run, test_pair):
    workdir, _ = trained_run
    img1, img2 = test_pair["image1"], test_pair["image2"]
    plain = load_predictor(workdir)
    strict = load_predictor(workdir, overrides={"subpix_radius": 3, "subpix_search": 2, "subpix_min_matches": 10**6})
    np.testing.assert_allclose(strict.predict(img1, img2), plain.predict(img1, img2), atol=1e-6)
    got, ref = strict.predict_with_matches(img1, img2), plain.predict_with_matches(img1, img2)
    for key in ("pts1", "pts2", "weights"):
        np.testing.assert_allclose(got[key], ref[key], atol=1e-5)


def test_subpix_min_sv_ratio_falls_back_on_near_rank_1_estimates(trained_run, test_pair, monkeypatch):
    """A refined F whose singular-value ratio is under ``subpix_min_sv_ratio`` is replaced by the
    network's own estimate (and the fallback's matches and weights); at or above it, the refined
    result stands. Network outputs made up as in the test above (GT matches 1-2 px off, network
    F = I, so the two paths differ); the ratio is spied on (F and the image sizes it gets), then
    stubbed."""
    from fmat_jax import subpixel

    workdir, _ = trained_run
    img1, img2 = test_pair["image1"], test_pair["image2"]
    sub = {"subpix_radius": 4, "subpix_search": 3, "subpix_min_score": 0.5, "subpix_min_matches": 8}
    base = load_predictor(workdir, overrides=sub)
    _, S1 = preprocess_image(img1, base.image_size)
    _, S2 = preprocess_image(img2, base.image_size)
    q1, truth = np.float64(test_pair["points1"]), np.float64(test_pair["points2"])
    guess = truth + np.random.default_rng(0).uniform(-1.5, 1.5, truth.shape)
    w_net = np.float32(np.random.default_rng(1).uniform(0.2, 1.0, len(q1)))
    out = {"pts1": transform_points_np(S1, q1)[None], "pts2": transform_points_np(S2, guess)[None],
           "weights": w_net[None], "weights_final": w_net[None], "F": np.eye(3)[None]}
    def run(pred):
        return pred.estimate(out, 0, S1, S2, img1, img2)
    refined = run(base)
    F_net = base.to_original(np.eye(3), S1, S2)
    assert min(np.abs(refined["F"] - F_net).max(), np.abs(refined["F"] + F_net).max()) > 1e-3
    fallback = {"F": F_net, "pts1": refined["pts1"], "pts2": guess, "weights": w_net}
    calls = []
    ratio = subpixel.geometry.singular_value_ratio
    stub = None

    def spy(F, size1, size2):
        calls.append((np.asarray(F, np.float64), tuple(size1), tuple(size2)))
        return ratio(F, size1, size2) if stub is None else stub

    monkeypatch.setattr(subpixel.geometry, "singular_value_ratio", spy)
    run(base)
    assert not calls  # 0: no test
    run(load_predictor(workdir, overrides={**sub, "subpix_min_sv_ratio": 1e-9}))
    F, size1, size2 = calls[-1]
    assert size1 == (img1.shape[1], img1.shape[0]) and size2 == (img2.shape[1], img2.shape[0])
    np.testing.assert_allclose(F / np.abs(F).max(), refined["F"], atol=1e-6)
    strict = load_predictor(workdir, overrides={**sub, "subpix_min_sv_ratio": 0.5})
    for stub, expected in ((0.49, fallback), (0.5, refined), (0.9, refined)):
        got = run(strict)
        for key in ("F", "pts1", "pts2", "weights"):
            np.testing.assert_allclose(got[key], expected[key], atol=1e-5, err_msg=f"ratio {stub}: {key}")


@pytest.mark.parametrize("overrides, match", [
    ({"subpix_radius": -1}, "subpix_radius: expected an integer >= 0"),
    ({"subpix_radius": 3, "subpix_min_matches": 4}, "subpix_min_matches"),
    ({"subpix_radius": 2.5}, "subpix_radius: expected an integer"),
    ({"subpix_radius": 3, "subpix_search": 0}, "subpix_search"),
    ({"subpix_radius": 3, "subpix_min_score": 1.0}, "subpix_min_score"),
    ({"subpix_radius": 3, "subpix_levels": -2}, "subpix_levels"),
    ({"subpix_radius": 3, "subpix_levels": 1.5}, "subpix_levels"),
    ({"subpix_radius": 3, "subpix_threshold_px": -1.0}, "subpix_threshold_px"),
    ({"subpix_radius": 3, "subpix_threshold_px": float("nan")}, "subpix_threshold_px"),
    ({"subpix_radius": 3, "subpix_min_sv_ratio": -0.1}, "subpix_min_sv_ratio"),
    ({"subpix_radius": 3, "subpix_min_sv_ratio": 1.0}, "subpix_min_sv_ratio"),
    ({"subpix_radius": 3, "subpix_min_sv_ratio": True}, "subpix_min_sv_ratio"),
])
def test_bad_subpix_values_raise(trained_run, overrides, match):
    with pytest.raises(ValueError, match=match):
        load_predictor(trained_run[0], overrides=overrides)


def test_subpix_needs_a_model_with_matches(tmp_path, tiny_cache):
    _fc_head_checkpoint(tmp_path, tiny_cache)
    with pytest.raises(ValueError, match="refinement needs a model with matches and the w8pt head"):
        load_predictor(tmp_path, overrides={"subpix_radius": 3})


def test_keypoint_grid_at_stride_8_is_the_models_own_keypoints(trained_run, predictor, test_pair):
    from fmat_jax.models import coords
    from fmat_jax.predict import keypoint_grid

    h, w = predictor.image_size
    np.testing.assert_array_equal(keypoint_grid(h, w, 8), np.asarray(coords.feature_positions(h // 8, w // 8, 8)))
    np.testing.assert_array_equal(keypoint_grid(8, 12, 4), [[1.5, 1.5], [5.5, 1.5], [9.5, 1.5],
                                                            [1.5, 5.5], [5.5, 5.5], [9.5, 5.5]])
    grid = keypoint_grid(10, 7, 3)  # whole blocks only: every point inside the image
    np.testing.assert_array_equal(grid, [[1, 1], [4, 1], [1, 4], [4, 4], [1, 7], [4, 7]])
    for h, w, s in ((10, 7, 7), (13, 9, 4), (384, 512, 5)):
        g = keypoint_grid(h, w, s)
        assert len(g) == (h // s) * (w // s) and g[:, 0].max() <= w - 1 and g[:, 1].max() <= h - 1
    eight = load_predictor(trained_run[0], overrides={"keypoint_stride": 8})
    np.testing.assert_allclose(eight.predict(test_pair["image1"], test_pair["image2"]),
                               predictor.predict(test_pair["image1"], test_pair["image2"]), atol=1e-6)


def test_keypoint_stride_runs_the_network_on_a_denser_grid(trained_run, reference_apply, test_pair):
    """``keypoint_stride=4``: the network's outputs are the in-memory model's with that grid as
    ``query1`` (four times the matches), mapped back to the original pixels; refinement runs on them."""
    from fmat_jax.predict import keypoint_grid

    workdir, c = trained_run
    img1, img2 = test_pair["image1"], test_pair["image2"]
    dense = load_predictor(workdir, overrides={"keypoint_stride": 4})
    h, w = dense.image_size
    grid = keypoint_grid(h, w, 4)
    assert grid.shape == (h * w // 16, 2)
    params = restore_for_inference(workdir)[0]
    inputs, S1, S2 = _inputs(dense, img1, img2)
    ref = reference_apply({"params": params}, {**inputs, "query1": grid[None]})
    res = dense.predict_with_matches(img1, img2)
    np.testing.assert_allclose(res["pts1"], transform_points_np(np.linalg.inv(S1), grid.astype(np.float64)), atol=1e-4)
    ref_pts2 = transform_points_np(np.linalg.inv(S2), np.asarray(ref["pts2"][0], np.float64))
    np.testing.assert_allclose(res["pts2"], ref_pts2, atol=1e-3)
    np.testing.assert_allclose(res["weights"], np.asarray(ref["weights_final"][0]), atol=1e-5)
    np.testing.assert_allclose(res["F"], Predictor.to_original(np.asarray(ref["F"][0]), S1, S2), atol=1e-5)
    refined = load_predictor(workdir, overrides={"keypoint_stride": 4, "subpix_radius": 4, "subpix_min_score": -1.0,
                                                 "subpix_min_matches": 8}).predict_with_matches(img1, img2)
    assert refined["pts1"].shape == (h * w // 16, 2) and np.all(np.isfinite(refined["F"]))


def test_match_bytes_per_pair_is_the_size_of_the_match_logits(trained_run, predictor, reference_apply, test_pair):
    """What the evaluation sizes its throughput stacks by: the bytes of one pair's coarse match
    logits, on the own grid and on the denser keypoint grid (four times the rows)."""
    workdir, _ = trained_run
    params = restore_for_inference(workdir)[0]
    for pred in (predictor, load_predictor(workdir, overrides={"keypoint_stride": 4})):
        inputs, _, _ = pred.prepare([test_pair["image1"]], [test_pair["image2"]])  # with query1 where set
        logits = reference_apply({"params": params}, inputs)["match_logits"]
        assert logits.dtype == np.float32 and logits.shape[0] == 1
        assert pred.match_bytes_per_pair() == logits.nbytes
    dense = load_predictor(workdir, overrides={"keypoint_stride": 4})
    assert dense.match_bytes_per_pair() == 4 * predictor.match_bytes_per_pair()


@pytest.mark.parametrize("stride, match", [(-1, "expected an integer >= 0"), (2.5, "expected an integer >= 0"),
                                           (True, "expected an integer >= 0"), (10**4, "fewer than one keypoint")])
def test_bad_keypoint_stride_raises(trained_run, stride, match):
    with pytest.raises(ValueError, match=f"keypoint_stride: {match}" if "integer" in match else match):
        load_predictor(trained_run[0], overrides={"keypoint_stride": stride})


def test_keypoint_stride_needs_the_w8pt_head(tmp_path, tiny_cache):
    _fc_head_checkpoint(tmp_path, tiny_cache)
    with pytest.raises(ValueError, match="keypoint_stride: a keypoint grid needs the e2e model with the w8pt head"):
        load_predictor(tmp_path, overrides={"keypoint_stride": 4})
    load_predictor(tmp_path, overrides={"keypoint_stride": 0})  # the own grid: fine


def test_roll_image_about_the_centre_moves_pixels_by_its_homography():
    img = np.zeros((60, 80), np.float32)
    img[10, 20] = 1.0  # (x, y) = (20, 10)
    same, eye = roll_image(img, 0.0)
    assert same is img and np.array_equal(eye, np.eye(3))
    for angle in (15.0, -30.0):
        out, H = roll_image(img, angle)
        assert out.shape == img.shape and out.dtype == img.dtype
        x, y, w = H @ [20.0, 10.0, 1.0]
        yy, xx = np.unravel_index(np.argmax(out), out.shape)
        assert abs(xx - x / w) <= 1 and abs(yy - y / w) <= 1
        np.testing.assert_allclose(H @ [39.5, 29.5, 1.0], [39.5, 29.5, 1.0], atol=1e-9)  # the centre stays
        assert np.isclose(np.degrees(np.arctan2(H[1, 0], H[0, 0])), angle)


def test_roll_search_keeps_the_rotation_with_the_most_inliers(trained_run, test_pair):
    """``roll_search_deg``: each rotation of image 2 is the plain estimate on the rotated image, mapped back
    (``F = Hᵀ F'``, ``pts2 = H⁻¹ pts2'``); the pair keeps the one with the most inliers (``roll_support``),
    and ``predict`` returns the same F; the network compiles once."""
    workdir, _ = trained_run
    img1, img2 = test_pair["image1"], test_pair["image2"]
    head = {"consensus_hypotheses": 16, "consensus_top": 2, "consensus_refine_iters": 1, "consensus_threshold_px": 3}
    plain = load_predictor(workdir, overrides=head)
    rs = load_predictor(workdir, overrides={**head, "roll_search_deg": 20, "roll_search_steps": 2})
    res = rs.predict_with_matches(img1, img2)
    assert rs.compiled_sizes() == 1
    _, _, S2 = _inputs(rs, img1, img2)
    want = {}
    for angle in (0.0, -10.0, 10.0, -20.0, 20.0):
        rotated, H = roll_image(gray_image(img2), angle)
        r = plain.predict_with_matches(img1, rotated)
        want[angle] = (rs.roll_support(r, S2), H, r)
    best = max(want, key=lambda a: (want[a][0], -abs(a)))
    support, H, r = want[best]
    assert res["roll_deg"] == best and res["roll_support"] == support == max(v[0] for v in want.values())
    Fw = H.T @ r["F"]
    np.testing.assert_allclose(res["F"], Fw / np.abs(Fw).max(), rtol=1e-6, atol=1e-9)
    np.testing.assert_allclose(res["pts2"], transform_points_np(np.linalg.inv(H), r["pts2"]), atol=1e-6)
    np.testing.assert_array_equal(res["pts1"], r["pts1"])
    np.testing.assert_array_equal(res["weights"], r["weights"])
    np.testing.assert_array_equal(rs.predict(img1, img2), res["F"])
    # roll_support counts the weighted matches within the head's threshold (3 model px times the resize)
    tau = 3.0 * np.sqrt(abs(np.linalg.det(S2[:2, :2]))) ** -1
    d2 = sampson_sq_np(res["F"], res["pts1"], res["pts2"])
    assert res["roll_support"] == int(np.sum((res["weights"] > 0) & (d2 < tau**2)))
