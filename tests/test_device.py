"""Every tensor a model uses follows .to(): moved to float64 (as a stand-in for another
device), each parameter and buffer, the sparse operators included, must come along, and the
forward passes and losses must run in float64 and agree with float32."""

import numpy as np
import pytest
import torch
from conftest import sphere

from gencorres.models.implicit import ImplicitVAE, sald_loss
from gencorres.models.mesh_generator import MeshGenerator, build_hierarchy, pca_init, r_d
from gencorres.models.regularizers import acap_hessian, induced_losses


def _all_tensors(module: torch.nn.Module):
    yield from module.named_parameters()
    yield from module.named_buffers()


def test_the_mesh_generator_moves_with_to():
    V, F = sphere(1.0, 16)
    h = build_hierarchy(V, F, levels=2)
    rng = np.random.default_rng(0)
    X = V[None] * (1 + 0.1 * rng.standard_normal((5, 1, 3)))  # (5, n, 3)
    Z0, mean, basis = pca_init(X, 4)
    torch.manual_seed(0)
    gen = MeshGenerator(h, 4, (8, 8), mean, basis)
    names = {n for n, _ in gen.named_buffers()}
    assert {"lap0", "lap1", "lap2", "up0", "up1"} <= names  # the operators are buffers
    assert not {"lap0", "up0"} & set(gen.state_dict())  # rebuilt, not stored
    z = torch.as_tensor(Z0)
    y32 = gen(z)
    gen64 = gen.to(torch.float64)
    for name, t in _all_tensors(gen64):
        assert t.dtype == torch.float64, name
    y64 = gen64(z.double())
    assert y64.dtype == torch.float64
    np.testing.assert_allclose(y64.detach().numpy(), y32.detach().numpy(), atol=1e-5)
    L = [acap_hessian(y.detach().numpy(), F) for y in y64]
    reg = r_d(gen64, z.double(), y64, L, n_dirs=2, generator_rng=torch.Generator().manual_seed(0))
    assert reg.dtype == torch.float64 and torch.isfinite(reg)
    reg.backward()
    assert all(p.grad is not None and p.grad.dtype == torch.float64
               for p in gen64.parameters() if p.requires_grad)


def test_the_implicit_generator_and_its_regularizers_move_with_to():
    torch.manual_seed(0)
    model = ImplicitVAE(latent=8, width=32, layers=4, encoder_width=32).to(torch.float64)
    for name, t in _all_tensors(model):
        assert t.dtype == torch.float64, name
    V, _ = sphere(0.5, 16)
    P = torch.as_tensor(V[None], dtype=torch.float64)  # (1, n, 3)
    z, mu, logvar = model.encode(P)
    assert z.dtype == torch.float64
    q = torch.rand(1, 64, 3, dtype=torch.float64) - 0.5
    d = (q.norm(dim=-1) - 0.5).abs()
    rec, _, _ = sald_loss(model.decoder, z, q, d, q / q.norm(dim=-1, keepdim=True), 0.1)
    assert rec.dtype == torch.float64
    reg = induced_losses(model.decoder, mu[0].detach(), grid=24, faces=400)
    if reg is None:
        pytest.skip("the untrained decoder has no surface at this latent")
    for k in ("r_geo", "r_cyc"):
        assert reg[k].dtype == torch.float64 and torch.isfinite(reg[k]), k


def test_cuda_without_a_gpu_is_one_clear_error():
    from gencorres.errors import GencorresError
    from gencorres.training import pick_device

    if torch.cuda.is_available():
        pytest.skip("this machine has CUDA")
    with pytest.raises(GencorresError, match="no CUDA device"):
        pick_device("cuda")
    assert pick_device("auto").type == "cpu"


def test_fit_with_cuda_and_no_gpu_fails_in_one_line_before_any_work(tmp_path):
    import subprocess
    import sys

    from gencorres.io import write_off

    if torch.cuda.is_available():
        pytest.skip("this machine has CUDA")
    V, F = sphere(1.0, 12)
    write_off(tmp_path / "scans" / "a.off", V, F)
    r = subprocess.run([sys.executable, "-m", "gencorres", "fit", str(tmp_path / "scans"),
                        "--out", str(tmp_path / "run"), "--device", "cuda"],
                       capture_output=True, text=True, timeout=300)
    assert r.returncode == 1 and r.stderr.strip().splitlines() == [
        "gencorres: error: --device cuda: no CUDA device is available here"], r.stderr
    assert not (tmp_path / "run").exists()


def test_threads_caps_torch_and_both_blas_pools_and_stage_two_s_workers():
    """`gencorres --threads 1` (or GENCORRES_THREADS): torch, numpy's OpenBLAS and scipy's
    (a library of its own) all run one thread, and stage II's workers read the limit; in
    a fresh process without the suite's own thread settings, which would hide it."""
    import os
    import subprocess
    import sys

    code = (
        "import json, os, scipy.sparse.linalg, torch\n"
        "from threadpoolctl import threadpool_info\n"
        "from gencorres.cli import cli\n"
        "before = [p['num_threads'] for p in threadpool_info()]\n"
        "try:\n"
        "    cli(['--threads', '1', 'inspect', '--help'])\n"
        "except SystemExit:\n"
        "    pass\n"
        "print(json.dumps({'before': before, 'after': [p['num_threads'] for p in "
        "threadpool_info()], 'apis': [p['user_api'] for p in threadpool_info()], "
        "'torch': torch.get_num_threads(), 'env': os.environ.get('GENCORRES_THREADS')}))\n")
    env = {k: v for k, v in os.environ.items()
           if k not in ("OMP_NUM_THREADS", "OPENBLAS_NUM_THREADS", "MKL_NUM_THREADS",
                        "GENCORRES_THREADS")}
    out = subprocess.run([sys.executable, "-c", code], env=env, capture_output=True,
                         text=True, check=True).stdout
    import json

    r = json.loads(out.strip().splitlines()[-1])
    assert r["apis"].count("blas") >= 1 and all(n == 1 for n in r["after"])
    assert r["torch"] == 1 and r["env"] == "1"
    if (os.cpu_count() or 1) > 1:  # the limit was not there before
        assert max(r["before"]) > 1
