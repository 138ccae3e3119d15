import pytest
import torch
from torch.func import jacfwd, vmap

from torchconic.check import ShapeError
from torchconic.rotations import rotvec_to_rotmat
from torchconic.skeleton import BonePoses, bone_chains, bone_levels, chain_kinematics, forward_kinematics, forward_kinematics_tangents

F64 = torch.float64


def tol(dtype):
    return {"atol": 1e-4, "rtol": 1e-5} if dtype == torch.float32 else {"atol": 1e-10, "rtol": 1e-10}


def random_tree(num_bones, seed=0):
    """Parents of a random tree with parents listed before children."""
    g = torch.Generator().manual_seed(seed)
    return [-1] + [int(torch.randint(0, b, (1,), generator=g)) for b in range(1, num_bones)]


def random_inputs(parents, batch=3, seed=0, dtype=F64, device="cpu"):
    g = torch.Generator().manual_seed(seed)
    nb = len(parents)
    root = torch.randn(batch, 3, generator=g, dtype=F64) * 50
    rotvecs = torch.randn(batch, nb, 3, generator=g, dtype=F64) * 0.8
    lengths = torch.rand(nb, generator=g, dtype=F64) * 40 + 10
    return (root.to(device=device, dtype=dtype), rotvec_to_rotmat(rotvecs).to(device=device, dtype=dtype),
            lengths.to(device=device, dtype=dtype))


def levels_of(parents, device="cpu"):
    return [torch.tensor(level, device=device) for level in bone_levels(parents)]


def reference_fk(root, local, parents, lengths):
    """Eqs (8)-(9) literally, one bone at a time in plain Python."""
    B, nb = local.shape[:2]
    e2 = torch.tensor([0.0, 1.0, 0.0], dtype=local.dtype, device=local.device)
    rotations = torch.zeros(B, nb, 3, 3, dtype=local.dtype, device=local.device)
    centers = torch.zeros(B, nb, 3, dtype=local.dtype, device=local.device)
    tips = torch.zeros(B, nb, 3, dtype=local.dtype, device=local.device)
    for n in range(B):
        for b in range(nb):
            chain = [b]  # c_b, root first after the reversal
            while parents[chain[-1]] >= 0:
                chain.append(parents[chain[-1]])
            chain = chain[::-1]
            glob = {}
            R = torch.eye(3, dtype=local.dtype, device=local.device)
            for m in chain:  # eq. (8): R^S_m = prod of R^B along c_m, root first
                R = R @ local[n, m]
                glob[m] = R
            t = root[n].clone()
            for m in chain[:-1]:  # eq. (9): proper ancestors contribute their full length
                t = t + lengths[m] * (glob[m] @ e2)
            t = t + 0.5 * lengths[b] * (glob[b] @ e2)
            rotations[n, b] = glob[b]
            centers[n, b] = t
            tips[n, b] = t + 0.5 * lengths[b] * (glob[b] @ e2)
    return rotations, centers, tips


# ------------------------------------------------------------------ bone_levels
def test_bone_levels_small_tree():
    #       0
    #     1   2
    #    3 4
    #    5
    assert bone_levels([-1, 0, 0, 1, 1, 3]) == [[0], [1, 2], [3, 4], [5]]


def test_bone_levels_single_bone_and_chain():
    assert bone_levels([-1]) == [[0]]
    assert bone_levels([-1, 0, 1, 2]) == [[0], [1], [2], [3]]


def test_bone_levels_cover_every_bone_once():
    parents = random_tree(30, seed=1)
    levels = bone_levels(parents)
    assert sorted(b for level in levels for b in level) == list(range(30))
    depth = {b: d for d, level in enumerate(levels) for b in level}
    for b, p in enumerate(parents):
        assert depth[b] == (0 if p < 0 else depth[p] + 1)


@pytest.mark.parametrize("parents", [[-1, -1, 0], [-1, 0, -1], [0, 0], []], ids=["two_roots", "late_root",
                                                                                     "no_root", "empty"])
def test_bone_levels_needs_one_root(parents):
    with pytest.raises(ValueError, match="root"):
        bone_levels(parents)


@pytest.mark.parametrize("parents", [[-1, 2, 0], [-1, 1], [-1, 0, 3, 1]], ids=["after", "self", "after2"])
def test_bone_levels_parent_after_child(parents):
    with pytest.raises(ValueError, match="before"):
        bone_levels(parents)


# ----------------------------------------------------------- forward_kinematics
@pytest.mark.parametrize("seed", [0, 1])
def test_forward_kinematics_equals_per_bone_loop(seed, device, dtype):
    parents = random_tree(12, seed=seed)
    root, local, lengths = random_inputs(parents, batch=2, seed=seed, dtype=dtype, device=device)
    poses = forward_kinematics(root, local, torch.tensor(parents, device=device), lengths, levels_of(parents, device))
    assert isinstance(poses, BonePoses)
    assert poses.rotations.shape == (2, 12, 3, 3) and poses.centers.shape == (2, 12, 3)
    assert poses.tips.shape == (2, 12, 3)
    assert poses.centers.dtype == dtype and poses.centers.device == root.device
    R, c, t = reference_fk(root, local, parents, lengths)
    torch.testing.assert_close(poses.rotations, R, **tol(dtype))
    torch.testing.assert_close(poses.centers, c, **tol(dtype))
    torch.testing.assert_close(poses.tips, t, **tol(dtype))


def test_bone_chains_root_first_padded_to_depth():
    assert bone_chains([-1, 0, 0, 1, 1, 3]) == [[0, 6, 6, 6], [0, 1, 6, 6], [0, 2, 6, 6], [0, 1, 3, 6],
                                                [0, 1, 4, 6], [0, 1, 3, 5]]
    assert bone_chains([-1]) == [[0]]


@pytest.mark.parametrize("seed", [0, 1, 2])
def test_chain_kinematics_equals_per_bone_loop(seed, device, dtype):
    parents = random_tree(15, seed=seed)
    root, local, lengths = random_inputs(parents, batch=3, seed=seed, dtype=dtype, device=device)
    poses = chain_kinematics(root, local, torch.tensor(bone_chains(parents), device=device), lengths)
    assert isinstance(poses, BonePoses) and poses.rotations.dtype == dtype
    for got, want in zip(poses, reference_fk(root, local, parents, lengths)):
        torch.testing.assert_close(got, want, **tol(dtype))


def test_forward_kinematics_chain_in_a_line():
    # identity rotations: a chain of bones along +y from the root
    parents = [-1, 0, 1]
    lengths = torch.tensor([10.0, 20.0, 30.0], dtype=F64)
    root = torch.tensor([[1.0, 2.0, 3.0]], dtype=F64)
    local = torch.eye(3, dtype=F64).expand(1, 3, 3, 3)
    poses = forward_kinematics(root, local, torch.tensor(parents), lengths, levels_of(parents))
    y = torch.tensor([0.0, 1.0, 0.0], dtype=F64)
    torch.testing.assert_close(poses.centers[0], root + torch.tensor([[5.0], [20.0], [45.0]], dtype=F64) * y)
    torch.testing.assert_close(poses.tips[0], root + torch.tensor([[10.0], [30.0], [60.0]], dtype=F64) * y)


def test_tips_are_centers_plus_half_length_along_y(device, dtype):
    parents = random_tree(9, seed=3)
    root, local, lengths = random_inputs(parents, batch=4, seed=3, dtype=dtype, device=device)
    poses = forward_kinematics(root, local, torch.tensor(parents, device=device), lengths, levels_of(parents, device))
    expected = poses.centers + 0.5 * lengths[:, None] * poses.rotations[..., :, 1]
    torch.testing.assert_close(poses.tips, expected, **tol(dtype))
    # every child starts at its parent's tip
    for b, p in enumerate(parents[1:], start=1):
        start = poses.centers[:, b] - 0.5 * lengths[b] * poses.rotations[:, b, :, 1]
        torch.testing.assert_close(start, poses.tips[:, p], **tol(dtype))


def test_rotations_are_products_root_first():
    parents = [-1, 0, 1]
    root, local, lengths = random_inputs(parents, batch=1, seed=4)
    poses = forward_kinematics(root, local, torch.tensor(parents), lengths, levels_of(parents))
    torch.testing.assert_close(poses.rotations[0, 2], local[0, 0] @ local[0, 1] @ local[0, 2])


def _fk_of_params(parents, lengths, levels):
    """Forward kinematics of one sample as a function of (root position, rotation vectors)."""
    nb = len(parents)

    def f(p):
        root = p[None, :3]
        local = rotvec_to_rotmat(p[3:].reshape(1, nb, 3))
        poses = forward_kinematics(root, local, torch.tensor(parents), lengths, levels)
        return poses.rotations[0], poses.centers[0], poses.tips[0]

    return f


@pytest.mark.parametrize("seed, scale", [(0, 0.0), (1, 0.7), (2, 1e-3)], ids=["rest", "random", "tiny"])
def test_tangents_equal_jacfwd(seed, scale):
    parents = random_tree(8, seed=seed)
    nb, batch = len(parents), 2
    levels = levels_of(parents)
    g = torch.Generator().manual_seed(seed)
    lengths = torch.rand(nb, generator=g, dtype=F64) * 40 + 10
    p = torch.cat([torch.randn(batch, 3, generator=g, dtype=F64) * 30,
                   torch.randn(batch, nb * 3, generator=g, dtype=F64) * scale], dim=1)
    D = p.shape[1]
    # input tangents with respect to every entry of p: (B, D, 3) and (B, NB, D, 3, 3)
    d_root = torch.eye(3, D, dtype=F64).T.expand(batch, -1, -1)
    d_local = vmap(jacfwd(lambda q: rotvec_to_rotmat(q[3:].reshape(nb, 3))))(p)  # (B, NB, 3, 3, D)
    d_local = d_local.permute(0, 1, 4, 2, 3)
    root = p[:, :3]
    local = rotvec_to_rotmat(p[:, 3:].reshape(batch, nb, 3))
    poses, d_poses = forward_kinematics_tangents(root, local, torch.tensor(parents), lengths, levels, d_root, d_local)
    plain = forward_kinematics(root, local, torch.tensor(parents), lengths, levels)
    for a, b in zip(poses, plain):
        torch.testing.assert_close(a, b, atol=0, rtol=0)
    assert d_poses.rotations.shape == (batch, nb, D, 3, 3)
    assert d_poses.centers.shape == (batch, nb, D, 3) and d_poses.tips.shape == (batch, nb, D, 3)
    J_rot, J_cen, J_tip = vmap(jacfwd(_fk_of_params(parents, lengths, levels)))(p)
    torch.testing.assert_close(d_poses.rotations, J_rot.permute(0, 1, 4, 2, 3), atol=1e-12, rtol=0)
    torch.testing.assert_close(d_poses.centers, J_cen.permute(0, 1, 3, 2), atol=1e-10, rtol=0)
    torch.testing.assert_close(d_poses.tips, J_tip.permute(0, 1, 3, 2), atol=1e-10, rtol=0)


def test_tangents_with_arbitrary_directions_equal_jvp():
    # the tangent output is linear in the input tangents: check it on random directions with torch.func.jvp
    parents = random_tree(7, seed=5)
    root, local, lengths = random_inputs(parents, batch=2, seed=5)
    levels = levels_of(parents)
    g = torch.Generator().manual_seed(6)
    D = 4
    d_root = torch.randn(2, D, 3, generator=g, dtype=F64)
    d_local = torch.randn(2, 7, D, 3, 3, generator=g, dtype=F64)
    _, d_poses = forward_kinematics_tangents(root, local, torch.tensor(parents), lengths, levels, d_root, d_local)

    def f(r, loc):
        return tuple(forward_kinematics(r, loc, torch.tensor(parents), lengths, levels))

    for d in range(D):
        _, (dR, dc, dt) = torch.func.jvp(f, (root, local), (d_root[:, d], d_local[:, :, d]))
        torch.testing.assert_close(d_poses.rotations[:, :, d], dR, atol=1e-12, rtol=0)
        torch.testing.assert_close(d_poses.centers[:, :, d], dc, atol=1e-10, rtol=0)
        torch.testing.assert_close(d_poses.tips[:, :, d], dt, atol=1e-10, rtol=0)


def test_autograd_through_forward_kinematics():
    parents = random_tree(6, seed=7)
    root, local, lengths = random_inputs(parents, batch=2, seed=7)
    root.requires_grad_(True)
    local.requires_grad_(True)

    def f(r, loc):
        return forward_kinematics(r, loc, torch.tensor(parents), lengths, levels_of(parents)).centers

    assert torch.autograd.gradcheck(f, (root, local))


@pytest.mark.parametrize(
    "root_shape, local_shape, name",
    [((2, 4), (2, 3, 3, 3), "root_position"), ((3,), (2, 3, 3, 3), "root_position"),
     ((2, 3), (2, 3, 3), "local_rotations"), ((2, 3), (2, 3, 4, 3), "local_rotations")],
)
def test_forward_kinematics_shape_errors(root_shape, local_shape, name):
    parents = [-1, 0, 0]
    with pytest.raises(ShapeError, match=name):
        forward_kinematics(torch.zeros(root_shape), torch.zeros(local_shape), torch.tensor(parents),
                           torch.ones(3), levels_of(parents))


def test_forward_kinematics_batch_sizes_must_agree():
    # root_position (B, 3) and local_rotations (B, NB, 3, 3) share B: a mismatch is a documented-shape error
    parents = [-1, 0, 0]
    with pytest.raises(ShapeError):
        forward_kinematics(torch.zeros(2, 3), torch.eye(3).expand(3, 3, 3, 3), torch.tensor(parents),
                           torch.ones(3), levels_of(parents))
