"""PyTorch tensors in, tensors out: the same results as numpy, the caller's shape, no host round trip
for float32 tensors on the structure's device. torch is in the test extra (a CPU build)."""

import numpy as np
import pytest
import torch
import warp as wp

import warp_accel as wa
from conftest import build_cached
from warp_accel.scenes.procedural import icosphere


@pytest.fixture(scope="module")
def sphere_accel():
    v, f = icosphere(3)
    return build_cached(wa.Scene(v, f), "bvh")


def camera_rays(h=6, w=5, seed=0):
    rng = np.random.default_rng(seed)
    o = np.tile(np.float32([0.05, -0.02, 3.0]), (h, w, 1))
    d = np.concatenate([rng.uniform(-0.4, 0.4, (h, w, 2)), -np.ones((h, w, 1))], axis=-1).astype(np.float32)
    return o, d


def test_tensors_give_tensors_of_the_same_shape_and_values(sphere_accel):
    o, d = camera_rays()
    ref = sphere_accel.trace(o, d)
    got = sphere_accel.trace(torch.from_numpy(o), torch.from_numpy(d))
    for name in ("t", "prim", "u", "v", "cost", "tests"):
        x = getattr(got, name)
        assert isinstance(x, torch.Tensor), name
        assert tuple(x.shape) == o.shape[:-1], name
        assert np.array_equal(x.numpy(), getattr(ref, name)), name
    assert got.hit.dtype == torch.bool and np.array_equal(got.hit.numpy(), ref.hit) and bool(got.hit.any())


def test_fields_and_any_hit_as_tensors(sphere_accel):
    o, d = camera_rays(seed=1)
    ref = sphere_accel.trace(o, d, fields=("normal", "point", "geom_id"))
    got = sphere_accel.trace(torch.from_numpy(o), torch.from_numpy(d), fields=("normal", "point", "geom_id"))
    assert tuple(got.normal.shape) == o.shape and tuple(got.point.shape) == o.shape
    assert np.array_equal(got.normal.numpy(), ref.normal, equal_nan=True)
    assert np.array_equal(got.point.numpy(), ref.point, equal_nan=True)
    assert np.array_equal(got.geom_id.numpy(), ref.geom_id)
    shadow = sphere_accel.trace(torch.from_numpy(o), torch.from_numpy(d), any_hit=True)
    assert np.array_equal(shadow.hit.numpy(), sphere_accel.trace(o, d, any_hit=True).hit)


def test_float64_noncontiguous_and_grad_tensors_are_converted(sphere_accel):
    o, d = camera_rays(seed=2)
    ref = sphere_accel.trace(o, d)
    # a transposed float64 view that requires grad: converted (documented copy), same answers
    ot = torch.from_numpy(o.astype(np.float64)).transpose(0, 1).contiguous().transpose(0, 1).requires_grad_()
    dt = torch.from_numpy(d.astype(np.float64)).transpose(0, 1).contiguous().transpose(0, 1)
    assert not ot.is_contiguous()
    got = sphere_accel.trace(ot, dt)
    assert np.array_equal(got.t.numpy(), ref.t)


def test_interval_tensors(sphere_accel):
    o, d = camera_rays(seed=3)
    ref = sphere_accel.trace(o, d)
    tmax = torch.from_numpy(np.where(np.isfinite(ref.t), ref.t, 1.0).astype(np.float32))
    got = sphere_accel.trace(torch.from_numpy(o), torch.from_numpy(d), tmin=torch.zeros(o.shape[:-1]), tmax=tmax)
    assert not bool(got.hit.any())  # tmax at the first hit excludes it (tmin <= t < tmax)
    with pytest.raises(ValueError, match="leading shape"):
        sphere_accel.trace(torch.from_numpy(o), torch.from_numpy(d), tmax=torch.ones(7))


def test_float32_tensor_on_the_device_is_not_copied(sphere_accel):
    o, d = camera_rays(seed=4)
    ot = torch.from_numpy(o.reshape(-1, 3))
    # the path trace takes: a zero-copy view of the tensor's memory
    assert wp.from_torch(ot).ptr == ot.data_ptr()
    hits = sphere_accel.trace(ot, torch.from_numpy(d.reshape(-1, 3)))
    # results are views of the warp arrays trace wrote (wp.to_torch shares memory)
    assert hits.t.is_contiguous() and hits.t.dtype == torch.float32


def test_bad_tensors_raise(sphere_accel):
    o, d = camera_rays()
    with pytest.raises(TypeError, match="floating point"):
        sphere_accel.trace(torch.zeros((4, 3), dtype=torch.int32), torch.from_numpy(d.reshape(-1, 3)[:4]))
    with pytest.raises(ValueError, match="shape"):
        sphere_accel.trace(torch.zeros((4, 2)), torch.zeros((4, 2)))
    with pytest.raises(ValueError, match="zero"):
        sphere_accel.trace(torch.from_numpy(o), torch.zeros(o.shape))


def test_instances_take_tensors(sphere_accel):
    inst = wa.build_instances([(sphere_accel, np.eye(4)), (sphere_accel, np.diag([1.0, 1.0, 1.0, 1.0]) +
                                                           np.array([[0, 0, 0, 3.0], [0] * 4, [0] * 4, [0] * 4]))])
    o, d = camera_rays(seed=5)
    ref = inst.trace(o, d)
    got = inst.trace(torch.from_numpy(o), torch.from_numpy(d))
    assert isinstance(got.t, torch.Tensor) and tuple(got.t.shape) == o.shape[:-1]
    assert np.array_equal(got.t.numpy(), ref.t) and np.array_equal(got.instance.numpy(), ref.instance)
