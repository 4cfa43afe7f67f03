"""The radiance core: VM factors, contraction, sampling, compositing, field I/O."""

import h5py
import numpy as np
import torch
import torch.nn.functional as F

from stages.common.radiance import vm_kernel
from stages.common.radiance.field import (
    FieldConfig,
    VMField,
    contract,
    dense_volume,
    dilate,
    resolution_schedule,
    vm_features,
    vm_features_separate,
)
from stages.common.radiance.rays import camera_rays, stratified_samples, surface_samples, unit_box_exit
from stages.common.radiance.volume import SamplingConfig, composite, render_image, render_rays, surface_depth


def _field(resolution=9, seed=0):
    return VMField(
        FieldConfig(density_rank=3, app_rank=4, hidden=16),
        resolution,
        np.zeros(3),
        1.0,
        torch.Generator().manual_seed(seed),
    )


def test_vm_factors_equal_the_dense_grid_they_stand_for():
    field = _field()
    coords = torch.rand(500, 3, generator=torch.Generator().manual_seed(1)) * 2 - 1
    with torch.no_grad():
        from_factors = vm_features(field.density_planes, field.density_lines, coords).sum(0)  # [R, N]
        dense = dense_volume(field.density_planes, field.density_lines)  # [R, z, y, x]
        grid = coords.reshape(1, -1, 1, 1, 3)
        trilinear = F.grid_sample(dense[None], grid, mode="bilinear", align_corners=True)[0, :, :, 0, 0]
    assert torch.allclose(from_factors, trilinear, atol=1e-5)


def test_stacked_layout_matches_one_call_per_plane():
    field = _field()
    coords = torch.rand(300, 3) * 2 - 1
    a = vm_features(field.app_planes, field.app_lines, coords)
    b = vm_features_separate(field.app_planes, field.app_lines, coords)
    assert torch.allclose(a, b, atol=1e-6)


def test_contraction_is_continuous_at_the_boundary_and_bounded():
    direction = torch.nn.functional.normalize(torch.randn(200, 3), dim=-1)
    direction = direction / direction.abs().amax(-1, keepdim=True)  # on the unit cube's surface
    inside, outside = contract(direction * (1 - 1e-6)), contract(direction * (1 + 1e-6))
    assert torch.allclose(inside, outside, atol=1e-5)
    far = contract(torch.randn(1000, 3) * 1e4)
    assert far.abs().max() <= 2.0 and far.abs().amax(-1).min() > 1.99
    near = torch.rand(100, 3) * 2 - 1
    assert torch.equal(contract(near), near)


def test_depth_guided_samples_concentrate_around_the_prior():
    centre = torch.full((2000,), 3.0)
    near = torch.full((2000,), 0.1)
    t = surface_samples(centre, 0.05, 16, near, 100.0, random=True)
    assert abs(float(t.mean()) - 3.0) < 0.01
    assert float(((t - 3.0).abs() < 3 * 0.15).float().mean()) > 0.99
    fixed = surface_samples(centre[:1], 0.05, 16, near[:1], 100.0, random=False)
    assert torch.allclose(fixed.mean(), torch.tensor(3.0), atol=1e-4)
    # Against stratified sampling, a far larger share of the guided samples lands near the surface.
    strat = stratified_samples(near, torch.full((2000,), 5.0), 100.0, 16, jitter=True)
    assert float(((strat - 3.0).abs() < 0.3).float().mean()) < 0.2


def test_stratified_samples_are_sorted_and_span_near_to_far():
    t = stratified_samples(torch.full((5,), 0.1), torch.full((5,), 2.0), 50.0, 32, jitter=True)
    assert (t[:, 1:] >= t[:, :-1]).all()
    assert (t >= 0.1).all() and (t <= 50.0).all() and t[:, -1].min() > 20


def test_composite_gives_the_known_answer_on_a_hand_made_ray():
    # Two slabs: the first absorbs half the light, the second everything left.
    t = torch.tensor([[1.0, 2.0, 3.0]])
    sigma = torch.tensor([[np.log(2.0), 0.0, 50.0]])
    rgb = torch.tensor([[[1.0, 0, 0], [0, 1.0, 0], [0, 0, 1.0]]])
    out = composite(sigma.float(), rgb, t, torch.ones(1))
    assert torch.allclose(out["weights"], torch.tensor([[0.5, 0.0, 0.5]]), atol=1e-5)
    assert torch.allclose(out["rgb"], torch.tensor([[0.5, 0.0, 0.5]]), atol=1e-5)
    assert torch.allclose(out["depth"], torch.tensor([2.0]), atol=1e-4)  # 0.5 * 1 + 0.5 * 3
    assert torch.allclose(out["acc"], torch.tensor([0.5]), atol=1e-5)  # reached before the open-ended last sample


def test_surface_depth_is_the_opacity_normalised_mean_and_far_where_empty():
    t = torch.tensor([[1.0, 2.0, 3.0, 1000.0], [1.0, 2.0, 3.0, 1000.0]])
    weights = torch.tensor([[0.0, 0.6, 0.0, 0.4], [0.0, 0.0, 0.0, 1.0]])
    # composite's depth would be 0.6 * 2 + 0.4 * 1000: the unreached light counted at the far bound.
    assert torch.allclose(surface_depth(weights, t), torch.tensor([2.0, 1000.0]))


def test_rays_follow_opencv_axes_and_z_depth():
    K = torch.tensor([100.0, 100.0, 50.0, 40.0])
    c2w = torch.eye(4)[None].repeat(2, 1, 1)
    c2w[1, :3, 3] = torch.tensor([1.0, 2.0, 3.0])
    o, d = camera_rays(K, c2w, torch.tensor([[50.0, 40.0], [150.0, 40.0]]))
    assert torch.allclose(d[0], torch.tensor([0.0, 0.0, 1.0]))
    assert torch.allclose(d[1], torch.tensor([1.0, 0.0, 1.0]))  # right of centre: +x, z stays 1
    assert torch.allclose(o[1], torch.tensor([1.0, 2.0, 3.0]))
    assert torch.allclose(unit_box_exit(torch.zeros(1, 3), torch.tensor([[0.0, 0.0, 0.5]])), torch.tensor([2.0]))


def test_a_surface_placed_in_the_factors_renders_at_its_depth():
    field = _field(resolution=33)
    with torch.no_grad():
        field.density_planes.zero_()
        field.density_lines.zero_()
        # Pair (x, y) x line z: a slab at field z = 0.5 (factor coordinate 0.25).
        field.density_planes[0, 0] = 1.0
        z = torch.linspace(-1, 1, 33)
        field.density_lines[0, 0, :, 0] = 30.0 * torch.exp(-(((z - 0.25) / 0.03) ** 2))
    o, d = torch.zeros(4, 3), torch.tensor([[0.0, 0.0, 1.0]]).repeat(4, 1)
    out = render_rays(field, o, d, SamplingConfig(strat=256, surface=0, bf16=False))
    # The slab is one voxel (0.125 field units) either side of z = 0.5; the ray stops in its front half.
    assert ((out["depth"] > 0.375) & (out["depth"] < 0.51)).all()
    assert (out["acc"] > 0.99).all()


def test_a_camera_at_the_cube_s_face_samples_the_space_ahead_of_it():
    # A field's last frames sit at its cube's face (the drift that closes it), so their rays leave the cube at
    # once. Disparity spacing from there crowded 44 of 48 samples into the first quarter field unit, and a
    # learnt surface further on went unseen.
    o, d = torch.tensor([[0.0, 0.0, 1.0]]), torch.tensor([[0.0, 0.0, 1.0]])
    t = render_rays(_field(), o, d, SamplingConfig(strat=48, surface=0, bf16=False))["t"][0]
    assert int(((t > 0.25) & (t < 1.0)).sum()) >= 12


def test_rays_whose_surface_is_placed_take_fewer_stratified_samples_and_the_rest_keep_theirs():
    field = _field(resolution=33)
    with torch.no_grad():
        field.density_planes.zero_()
        field.density_lines.zero_()
        field.density_planes[0, 0, 17:, 17:] = 1.0  # a slab at z = 0.5 over one quadrant of the first plane pair
        z = torch.linspace(-1, 1, 33)
        field.density_lines[0, 0, :, 0] = 30.0 * torch.exp(-(((z - 0.25) / 0.03) ** 2))
    # Through the slab (placed by the field's own depth), through empty space, and guided by a given depth.
    o = torch.tensor([[0.5, 0.5, 0.0], [-0.5, -0.5, 0.0], [-0.5, -0.5, 0.0]])
    d = torch.tensor([[0.0, 0.0, 1.0]]).repeat(3, 1)
    guide = torch.tensor([float("nan"), float("nan"), 0.7])
    spec = SamplingConfig(strat=24, placed_strat=8, surface=4, bf16=False)
    with torch.no_grad():
        mixed = render_rays(field, o, d, spec, guide=guide)
        alone = [render_rays(field, o[i : i + 1], d[i : i + 1], spec, guide=guide[i : i + 1]) for i in range(3)]
    assert [part["t"].shape[1] for part in alone] == [12, 28, 12] and mixed["t"].shape == (3, 28)
    assert 0.375 < float(mixed["depth"][0]) < 0.51 and float(mixed["acc"][1]) < 0.1
    for i, part in enumerate(alone):
        n = part["t"].shape[1]
        for name in ("rgb", "depth", "acc"):
            assert torch.allclose(mixed[name][i], part[name][0])
        # Padding goes in front, with no weight: sums and the open-ended last sample are the ray's own.
        assert torch.equal(mixed["t"][i, -n:], part["t"][0]) and not mixed["weights"][i, :-n].any()
        assert torch.allclose(
            surface_depth(mixed["weights"][i : i + 1], mixed["t"][i : i + 1]), surface_depth(part["weights"], part["t"])
        )
    # Without the option every ray keeps its stratified samples.
    assert render_rays(field, o, d, SamplingConfig(strat=24, surface=4, bf16=False), guide=guide)["t"].shape == (3, 28)


def test_a_render_without_gradients_composites_as_training_does():
    # The renderer's samples, weights and colours are the training's, gradients aside.
    field = _field(resolution=33, seed=5)
    with torch.no_grad():
        field.density_planes[0, 0, 17:, 17:] += 1.0  # a slab at z = 0.5 over one quadrant, in a faint cloud
        z = torch.linspace(-1, 1, 33)
        field.density_lines[0, 0, :, 0] += 30.0 * torch.exp(-(((z - 0.25) / 0.03) ** 2))
    g = torch.Generator().manual_seed(6)
    o = torch.cat([torch.rand(64, 2, generator=g) * 1.6 - 0.8, torch.zeros(64, 1)], -1)
    d = torch.nn.functional.normalize(torch.randn(64, 3, generator=g) * 0.2 + torch.tensor([0.0, 0.0, 1.0]), dim=-1)
    spec = SamplingConfig(strat=24, placed_strat=8, surface=4, bf16=False)
    vm_kernel.use("torch")  # the fused density runs only without gradients; compare like with like
    try:
        with torch.no_grad():
            rendered = render_rays(field, o, d, spec)
        trained = render_rays(field, o, d, spec)
    finally:
        vm_kernel.use("auto")
    assert trained["rgb"].requires_grad and (rendered["acc"] > 0.5).any() and (rendered["rgb"] > 0).any()
    for name in ("rgb", "depth", "acc", "weights", "t"):
        torch.testing.assert_close(rendered[name], trained[name].detach(), rtol=0, atol=0)


def test_a_depth_only_render_gives_the_full_render_s_depth_and_opacity():
    field = _field(resolution=17, seed=3)
    with torch.no_grad():
        field.density_planes.mul_(40.0)  # a cloudy field, so that depth and opacity vary over the view
    K = torch.tensor([20.0, 20.0, 12.0, 9.0])
    c2w = torch.eye(4)
    c2w[:3, 3] = torch.tensor([0.1, -0.2, -0.5])
    spec = SamplingConfig(strat=24, surface=4)
    full = render_image(field, K, c2w, 24, 18, spec)
    depth_only = render_image(field, K, c2w, 24, 18, spec, colour=False)
    assert torch.equal(depth_only["depth"], full["depth"]) and torch.equal(depth_only["acc"], full["acc"])
    assert full["rgb"].abs().sum() > 0 and not depth_only["rgb"].any()
    assert full["acc"].std() > 0.01


def test_upsampling_keeps_the_field_and_occupancy_skips_empty_space():
    field = _field(resolution=17)
    coords = torch.rand(200, 3) * 1.6 - 0.8
    before = field.density(coords)
    field.upsample(33)
    assert field.density_planes.shape[-1] == 33 and field.density_planes.is_contiguous(
        memory_format=torch.channels_last
    )
    assert torch.allclose(field.density(coords), before, rtol=0.05, atol=1e-4)
    with torch.no_grad():
        field.density_planes.zero_()
        field.density_planes[0, 0, :10] = 40.0  # dense only where the factor coordinate y < -0.4
        field.density_lines.fill_(1.0)
    field.update_occupancy(cells=64)
    # Inside the uncontracted cube (|coordinate| < 0.5): occupied at y = -0.45, skipped at y = 0.3.
    pts = torch.tensor([[0.0, -0.45, 0.0], [0.1, 0.3, -0.1], [0.0, 0.3, 0.2]])
    assert field.occupied(pts).tolist() == [True, False, False]


def test_occupancy_does_not_depend_on_the_slabs_it_is_computed_in():
    field = _field(resolution=17)
    with torch.no_grad():
        generator = torch.Generator().manual_seed(3)
        field.density_planes.normal_(0, 2, generator=generator)
        field.density_lines.normal_(0, 2, generator=generator)
    whole = field.update_occupancy(cells=24, threshold=0.9, min_share=0.0, chunk=24**3)
    mask = field.occupancy.clone()
    sliced = field.update_occupancy(cells=24, threshold=0.9, min_share=0.0, chunk=1)  # one z slice at a time
    assert 0.05 < whole < 0.95 and sliced == whole and torch.equal(field.occupancy, mask)


def test_occupancy_dilation_is_a_3x3x3_max_pool():
    generator = torch.Generator().manual_seed(4)
    for shape, share in [((20, 17, 9), 0.02), ((6, 5, 4), 0.3), ((1, 3, 2), 0.5), ((1, 1, 1), 1.0)]:
        mask = torch.rand(shape, generator=generator) < share
        pooled = F.max_pool3d(mask.float()[None, None], 3, stride=1, padding=1)[0, 0] > 0
        assert torch.equal(dilate(mask), pooled)


def test_field_round_trips_through_hdf5(tmp_path):
    field = _field()
    field.update_occupancy(cells=8, min_share=0.0)
    with h5py.File(tmp_path / "f.h5", "w") as f:
        field.write(f.create_group("fields/000"))
    with h5py.File(tmp_path / "f.h5") as f:
        back = VMField.read(f["fields/000"])
    coords = torch.rand(50, 3) * 2 - 1
    dirs = torch.nn.functional.normalize(torch.randn(50, 3), dim=-1)
    assert torch.allclose(back.density(coords), field.density(coords))
    assert torch.allclose(back.radiance(coords, dirs), field.radiance(coords, dirs))
    assert torch.equal(back.occupancy, field.occupancy)


def test_resolution_schedule_is_log_spaced_in_voxels():
    steps = resolution_schedule(64**3, 128, 3)
    assert steps[-1] == 128 and steps == sorted(steps)
    voxels = np.array([64] + steps, float) ** 3
    assert np.allclose(np.diff(np.log(voxels)), np.log(voxels[1] / voxels[0]), rtol=0.05)


def test_the_shader_input_equals_the_concatenated_encodings_in_value_and_gradient():
    from stages.common.radiance.field import _EncodedInputs, positional_encoding

    g = torch.Generator().manual_seed(4)
    features = torch.randn(257, 5, generator=g, requires_grad=True)
    dirs = torch.nn.functional.normalize(torch.randn(257, 3, generator=g), dim=-1).requires_grad_()
    reference = torch.cat([features, positional_encoding(features, 2), dirs, positional_encoding(dirs, 3)], -1)
    for dtype in (None, torch.bfloat16):
        out = _EncodedInputs.apply(features, dirs, 2, 3, dtype)
        expected = reference if dtype is None else reference.to(dtype)
        assert out.dtype == expected.dtype and torch.equal(out, expected)
        upstream = torch.randn(out.shape, generator=g).to(out.dtype)
        got = torch.autograd.grad(out, (features, dirs), upstream)
        want = torch.autograd.grad(expected, (features, dirs), upstream, retain_graph=True)
        for a, b in zip(got, want):
            torch.testing.assert_close(a, b, atol=1e-6, rtol=1e-6)


def test_bf16_shading_runs_only_where_the_cpu_computes_bfloat16(monkeypatch):
    """Emulated bfloat16 is far slower than float32: without it in hardware the shader runs in float32."""
    import stages.common.radiance.volume as volume

    field = _field(resolution=17, seed=4)
    generator = torch.Generator().manual_seed(5)
    o, d = torch.zeros(64, 3), F.normalize(torch.randn(64, 3, generator=generator) + torch.tensor([0, 0, 2.0]), dim=-1)
    with torch.no_grad():
        field.density_lines.add_(2.0)  # dense enough that most samples are shaded
        fp32 = render_rays(field, o, d, SamplingConfig(strat=32, surface=0, bf16=False))["rgb"]
        rendered = {}
        for native in (False, True):
            monkeypatch.setattr(volume, "cpu_computes_bf16", lambda native=native: native)
            rendered[native] = render_rays(field, o, d, SamplingConfig(strat=32, surface=0, bf16=True))["rgb"]
    assert torch.equal(rendered[False], fp32)
    assert not torch.equal(rendered[True], fp32)
    torch.testing.assert_close(rendered[True], fp32, atol=2e-2, rtol=0)
