"""The learned full-resolution refiner: patches, the module's properties, its training, its place in inference."""

from __future__ import annotations

import dataclasses
import json
import sys

import cv2
import jax
import jax.numpy as jnp
import numpy as np
import pytest

from conftest import ROOT
from fmat_jax import refiner_lib, subpixel
from fmat_jax.inference import InferenceOptions, head_fields, parse_overrides
from fmat_jax.models import default_model_config
from fmat_jax.models.refiner import Refiner, gather_patches

sys.path.insert(0, str(ROOT / "tests"))
from _reference import skew  # noqa: E402
from test_pipeline import HOMOG, homography_pair  # noqa: E402

TINY = dict(channels=(8, 8), dilations=(1, 2), descriptor_dim=8, search=3)


def _texture(h, w, seed):
    rng = np.random.default_rng(seed)
    return np.float32(cv2.GaussianBlur(rng.uniform(0, 1, (h, w)), (0, 0), 1.5))


def test_gather_patches_is_the_clamped_crop():
    img = np.arange(7 * 9, dtype=np.float32).reshape(7, 9)
    corners = np.array([[2, 1], [-2, -1], [7, 5]], np.int32)
    got = np.asarray(gather_patches(jnp.asarray(img), jnp.asarray(corners), 4))
    for (x, y), patch in zip(corners, got):
        ys = np.clip(np.arange(y, y + 4), 0, 6)
        xs = np.clip(np.arange(x, x + 4), 0, 8)
        np.testing.assert_array_equal(patch, img[np.ix_(ys, xs)])


@pytest.fixture(scope="module")
def refiner_and_params():
    model = Refiner(**TINY)
    img = jnp.asarray(_texture(40, 56, 0))
    pts = jnp.asarray([[20.3, 15.7], [5.0, 5.0]], jnp.float32)
    params = model.init(jax.random.PRNGKey(0), img, img, pts, pts)["params"]
    return model, params


def test_output_lies_in_the_window_and_jit_vmap_agree(refiner_and_params):
    model, params = refiner_and_params
    rng = np.random.default_rng(1)
    imgs1 = np.stack([_texture(40, 56, s) for s in (1, 2)])
    imgs2 = np.stack([_texture(40, 56, s) for s in (3, 4)])
    p1 = np.float32(rng.uniform(0, 55, (2, 30, 2)))
    p2 = np.float32(rng.uniform(-3, 58, (2, 30, 2)))  # some outside the image: clamped patches
    apply = lambda a, b, q1, q2: model.apply({"params": params}, a, b, q1, q2)  # noqa: E731
    eager = [apply(imgs1[i], imgs2[i], p1[i], p2[i]) for i in range(2)]
    batched = jax.jit(jax.vmap(apply))(imgs1, imgs2, p1, p2)
    for i in range(2):
        np.testing.assert_allclose(batched[0][i], eager[i][0], atol=1e-4)
        np.testing.assert_allclose(batched[1][i], eager[i][1], atol=1e-5)
        off = np.asarray(eager[i][0]) - np.round(p2[i])
        assert np.all(np.abs(off) <= TINY["search"] + 1e-5)
        assert np.all(np.abs(np.asarray(eager[i][1])) <= 1 + 1e-5)


def test_flat_images_give_finite_outputs_and_gradients(refiner_and_params):
    model, params = refiner_and_params
    flat = jnp.full((40, 56), 0.5, jnp.float32)
    pts = jnp.asarray([[10.0, 10.0], [30.5, 20.25]], jnp.float32)

    def loss(p):
        out, score = model.apply({"params": p}, flat, flat, pts, pts + 0.7)
        return jnp.sum(out) + jnp.sum(score)

    value, grads = jax.value_and_grad(loss)(params)
    assert np.isfinite(float(value))
    assert all(np.all(np.isfinite(g)) for g in jax.tree_util.tree_leaves(grads))


def test_bad_fields_raise():
    with pytest.raises(ValueError, match="model.channels and model.dilations"):
        Refiner(channels=(8, 8), dilations=(1,))
    with pytest.raises(ValueError, match="model.search"):
        Refiner(search=0)
    with pytest.raises(ValueError, match="unknown fields"):
        refiner_lib.build_refiner({"name": "refiner", "chanels": (8,)})


def _manifest(tmp_path, name, pairs):
    lines = []
    for k, (a, b) in enumerate(pairs):
        pa, pb = tmp_path / f"{name}{k}a.png", tmp_path / f"{name}{k}b.png"
        cv2.imwrite(str(pa), a)
        cv2.imwrite(str(pb), b)
        F = skew([1000.0, 50.0, 1.0]) @ HOMOG
        lines.append(json.dumps({"image1": pa.name, "image2": pb.name, "F": F.tolist()}))
    path = tmp_path / f"{name}.jsonl"
    path.write_text("\n".join(lines) + "\n")
    return path


@pytest.fixture(scope="module")
def trained_refiner(tmp_path_factory):
    """A tiny refiner trained on two homography pairs (their verified SIFT matches), in a run folder."""
    tmp = tmp_path_factory.mktemp("refiner")
    pair = homography_pair()
    config = refiner_lib.default_config()
    config.model.update(TINY)
    config.data.manifest_train = str(_manifest(tmp, "train", [pair, pair]))
    config.data.manifest_val = str(_manifest(tmp, "val", [pair]))
    config.data.gt_matches_dir = str(tmp / "gt")
    config.data.gt_num = 128
    config.data.matches_per_pair = 64
    config.data.displacement_px = 2.0
    config.data.augment_photometric = 0.0
    config.train.batch_size = 2
    config.train.num_steps = 60
    config.train.eval_every = 30
    config.train.checkpoint_every = 30
    config.train.progress = False
    config.optim.learning_rate = 3e-3
    config.optim.warmup_steps = 5
    workdir = tmp / "run"
    summary = refiner_lib.train_and_evaluate(config, workdir)
    return config, workdir, summary


def test_training_learns_and_resumes(trained_refiner):
    config, workdir, summary = trained_refiner
    # the refined matches are closer to the true ones than the displaced guesses (can fail)
    assert summary["val/median_px"] < 0.6 * summary["val/init_median_px"], summary
    rows = [json.loads(line) for line in (workdir / "metrics.jsonl").read_text().splitlines()]
    assert [r["step"] for r in rows if "val/median_px" in r] == [30, 60]
    # a rerun of the finished run trains nothing and reports the same model
    again = refiner_lib.train_and_evaluate(config, workdir)
    assert again["val/median_px"] == pytest.approx(summary["val/median_px"], rel=1e-6)
    # a different model in the same folder is refused
    other = config.copy_and_resolve_references()
    other.model.descriptor_dim = 4
    with pytest.raises(ValueError, match="config.model differs"):
        refiner_lib.train_and_evaluate(other, workdir)


def test_load_refiner_and_reject_other_checkpoints(trained_refiner, tmp_path):
    _, workdir, _ = trained_refiner
    _, _, refine = refiner_lib.load_refiner(str(workdir))
    img = np.float32(_texture(40, 56, 5))
    out, score = refine(img, img, np.float32([[20.0, 20.0]]), np.float32([[21.0, 19.0]]))
    assert out.shape == (1, 2) and score.shape == (1,)
    with pytest.raises(ValueError, match="not a refiner checkpoint"):
        refiner_lib.load_refiner("quickstart")  # a shipped E2E model
    with pytest.raises(FileNotFoundError):
        refiner_lib.load_refiner(str(tmp_path / "missing"))


def test_inference_options_take_a_refiner_path():
    opts = InferenceOptions.parse("subpix_refiner=runs/refiner_kitti&subpix_min_score=0.5")
    assert opts.subpix_refiner == "runs/refiner_kitti" and opts.refines and opts.subpix_radius == 0
    assert parse_overrides("subpix_refiner=kitti_refiner") == {"subpix_refiner": "kitti_refiner"}
    assert InferenceOptions.from_overrides(opts.as_overrides()) == opts
    with pytest.raises(ValueError, match="subpix_refiner: expected a refiner run folder"):
        InferenceOptions(subpix_refiner=3)


def test_reestimate_with_a_refiner_gates_and_refits():
    """The learned path of inference with a stand-in refiner that returns the true matches and a
    score: the weighted matches move to the truth, those scored under subpix_min_score are gated
    out, F is fit_refined's; without the loaded refiner it is an error."""
    img1 = np.float32(_texture(96, 128, 3))
    img2 = img1.copy()
    rng = np.random.default_rng(4)
    n = 80
    p1 = np.stack([rng.uniform(16, 112, n), rng.uniform(16, 80, n)], -1)
    truth = p1 + [1.3, -0.6]
    guess = truth + rng.uniform(-1.0, 1.0, truth.shape)
    w_net = np.float32(rng.uniform(0.2, 1.0, n) * (rng.uniform(size=n) > 0.4))
    score_of = {tuple(np.float32(g)): s for g, s in zip(guess, rng.uniform(0, 1, n))}
    calls = []

    def fake_refiner(a, b, q1, q2):
        calls.append(q2.shape[0])
        return q1 + np.float32([1.3, -0.6]), np.float32([score_of.get(tuple(q), 0.0) for q in q2])

    unrefined = {"F": np.eye(3), "pts1": p1, "pts2": guess, "weights": np.float64(w_net)}
    head = head_fields(default_model_config("sift_pointcn"))
    opts = InferenceOptions(subpix_refiner="stand-in", subpix_min_score=0.3, subpix_min_matches=8)
    got = subpixel.reestimate(img1, img2, unrefined, w_net, scale1=1.0, scale2=1.0, options=opts, head=head,
                              refiner=fake_refiner)
    weighted = w_net > 0
    assert calls == [subpixel.padded_size(int(weighted.sum()), cap=n)]
    scores = np.float32([score_of[tuple(np.float32(g))] for g in guess])
    np.testing.assert_allclose(got["weights"], w_net * (scores > 0.3), atol=1e-6)
    np.testing.assert_allclose(got["pts2"][weighted], truth[weighted], atol=1e-4)
    np.testing.assert_array_equal(got["pts2"][~weighted], np.float32(guess)[~weighted])
    with pytest.raises(ValueError, match="needs the loaded refiner"):
        subpixel.reestimate(img1, img2, unrefined, w_net, scale1=1.0, scale2=1.0, options=opts, head=head)
    same = subpixel.reestimate(img1, img2, unrefined, w_net, scale1=1.0, scale2=1.0,
                               options=dataclasses.replace(opts, subpix_min_score=0.999), head=head,
                               refiner=fake_refiner)
    assert same is unrefined


def test_predictor_refines_with_the_learned_refiner(tiny_trained_run, trained_refiner):
    """``load_predictor(..., overrides={"subpix_refiner": run})``: the network's weighted matches,
    in the images' pixels, are the refiner's output on them and the others stay where they were."""
    from fmat_jax.data.examples import load_native
    from fmat_jax.data.sources import load_splits
    from fmat_jax.predict import load_predictor
    from test_predict import made_up_network_outputs

    workdir, c = tiny_trained_run
    _, refiner_dir, _ = trained_refiner
    pair = load_native(load_splits(c.data)["test"][0])
    sub = load_predictor(workdir, overrides={"subpix_refiner": str(refiner_dir), "subpix_min_score": -1.0,
                                             "subpix_min_matches": 8})
    assert sub.options.refines and sub.options.subpix_radius == 0
    img1, img2 = pair["image1"], pair["image2"]
    S1, S2, q1, _, guess, w_net, out = made_up_network_outputs(sub, pair, sparse=True)
    got = sub.estimate(out, 0, S1, S2, img1, img2)
    _, _, refine = refiner_lib.load_refiner(str(refiner_dir))
    g1, g2 = np.float32(img1) / 255, np.float32(img2) / 255
    weighted = w_net > 0
    p2r, _ = refine(g1, g2, np.float32(q1[weighted]), np.float32(guess[weighted]))
    np.testing.assert_allclose(got["pts2"][weighted], p2r, atol=1e-3)
    np.testing.assert_allclose(got["pts2"][~weighted], guess[~weighted], atol=1e-3)
    assert got["F"].shape == (3, 3) and np.all(np.isfinite(got["F"]))


def test_shipped_refiners_load_and_are_not_predictors():
    from fmat_jax import pretrained
    from fmat_jax.predict import load_predictor

    names = [n for n in pretrained.names() if pretrained.card(n).get("model") == "refiner"]
    assert "kitti_refiner" in names
    rng = np.random.default_rng(9)
    img = _texture(60, 80, 9)
    moved = np.roll(img, (1, 2), axis=(0, 1))  # image 2 = image 1 moved by (2, 1) px
    p1 = np.float32(rng.uniform(15, 45, (20, 2)))
    guess = p1 + np.float32([2, 1]) + np.float32(rng.uniform(-2.5, 2.5, (20, 2)))
    for name in names:
        model, _, refine = refiner_lib.load_refiner(name)
        out, score = (np.asarray(a) for a in refine(img, moved, p1, guess))
        assert np.all(np.abs(out - np.round(guess)) <= model.search) and np.isfinite(score).all()
        # a trained refiner brings the guesses (up to 2.5 px off) back to the true matches
        err = np.linalg.norm(out - (p1 + [2, 1]), axis=1)
        err0 = np.linalg.norm(guess - (p1 + [2, 1]), axis=1)
        assert np.median(err) < 0.35 and np.mean(err) < 0.4 * np.mean(err0), (name, err, err0)
        with pytest.raises(ValueError, match="not an F estimator; run it with an E2E model as its subpix_refiner"):
            load_predictor(name)


def test_a_failed_first_start_leaves_no_folder(tmp_path):
    config = refiner_lib.default_config()
    config.data.manifest_train = str(tmp_path / "missing_train.jsonl")
    config.data.manifest_val = str(tmp_path / "missing_val.jsonl")
    with pytest.raises(FileNotFoundError, match="missing_train.jsonl"):
        refiner_lib.train_and_evaluate(config, tmp_path / "run")
    assert not (tmp_path / "run").exists()
    bad = config.copy_and_resolve_references()
    bad.data.displacement_px = 5.0
    with pytest.raises(ValueError, match=r"data.displacement_px: expected pixels in \[0, model.search = 4\)"):
        refiner_lib.train_and_evaluate(bad, tmp_path / "run")


def test_data_reads_16_bit_images_into_the_unit_range(tmp_path):
    """A manifest of 16-bit PNGs: the refiner's images are in [0, 1] as for 8-bit ones."""
    a, b = homography_pair()
    config = refiner_lib.default_config()
    config.data.gt_matches_dir = str(tmp_path / "gt")
    config.data.gt_num = 32
    eight = refiner_lib.RefinerData(_manifest(tmp_path, "u8", [(a, b)]), config.data, progress=False)
    sixteen = refiner_lib.RefinerData(_manifest(tmp_path, "u16", [(np.uint16(a) * 257, np.uint16(b) * 257)]),
                                      config.data, progress=False)
    ex8 = eight.example(0, np.random.default_rng(0), config.data, augment=False)
    ex16 = sixteen.example(0, np.random.default_rng(0), config.data, augment=False)
    assert ex16["image1"].dtype == np.float32 and 0.5 < ex16["image1"].max() <= 1.0
    np.testing.assert_allclose(ex16["image1"], ex8["image1"], atol=1e-6)


def _bilinear(img, pts):
    """``img`` ``(H, W)`` at ``pts`` ``(N, 2)`` ``(x, y)``, bilinear (cv2.remap)."""
    xy = np.asarray(pts, np.float32)
    return cv2.remap(img, xy[:, :1], xy[:, 1:], cv2.INTER_LINEAR)[:, 0]


def test_roll_augmentation_moves_image_2_and_its_matches_together(tmp_path):
    """``data.augment_roll_deg``: image 2 rolled about its centre, its true matches moved by the same
    homography (the rolled image at a moved match is the original at the match), the draws of matches and
    displacements unchanged, matches leaving the image masked; off at 0 and without ``augment``."""
    a, b = homography_pair()
    config = refiner_lib.default_config()
    config.data.gt_matches_dir = str(tmp_path / "gt")
    config.data.gt_num = 64
    config.data.augment_photometric = 0.0
    data = refiner_lib.RefinerData(_manifest(tmp_path, "roll", [(a, b)]), config.data, progress=False)
    plain = data.example(0, np.random.default_rng(3), config.data, augment=False)
    off = data.example(0, np.random.default_rng(3), config.data, augment=True)  # augment_roll_deg 0: off
    for key in plain:
        np.testing.assert_array_equal(off[key], plain[key])
    config.data.augment_roll_deg = 25.0
    assert data.example(0, np.random.default_rng(3), config.data, augment=False)["target2"].tolist() == \
        plain["target2"].tolist()
    rolled = data.example(0, np.random.default_rng(3), config.data, augment=True)
    np.testing.assert_array_equal(rolled["pts1"], plain["pts1"])
    np.testing.assert_allclose(rolled["init2"] - rolled["target2"], plain["init2"] - plain["target2"], atol=1e-4)
    moved = np.linalg.norm(rolled["target2"] - plain["target2"], axis=1)
    assert np.median(moved) > 5.0  # a roll of up to 25 degrees moves most matches by pixels
    inside = rolled["mask"] > 0
    assert inside.sum() >= 0.5 * (plain["mask"] > 0).sum() and np.all(inside <= (plain["mask"] > 0))
    h, w = rolled["image2"].shape
    assert np.all((rolled["target2"][inside] >= 0) & (rolled["target2"][inside] <= [w - 1, h - 1]))
    diff = np.abs(_bilinear(rolled["image2"], rolled["target2"][inside]) -
                  _bilinear(plain["image2"], plain["target2"][inside]))
    assert np.median(diff) < 0.02, np.median(diff)
    bad = config.copy_and_resolve_references()
    bad.data.manifest_train = bad.data.manifest_val = "x.jsonl"
    bad.data.augment_roll_deg = 200.0
    with pytest.raises(ValueError, match=r"data.augment_roll_deg: expected degrees in \[0, 180\], got 200"):
        refiner_lib.check_config(bad)
