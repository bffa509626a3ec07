"""Every layer kind has a shape rule and a torch implementation, and the torch
modules produce exactly the shapes the compiler inferred, for every shipped spec."""

from __future__ import annotations

from pathlib import Path

import pytest
import torch
from lower_helpers import ROOT, program, random_obs

from compodsl import registry
from compodsl.lower.layers import IMPLS
from compodsl.lower.policy import gather_input
from compodsl.passes.layer_shapes import RULES

SHIPPED = sorted(str(p.relative_to(ROOT)) for p in (ROOT / "specs").rglob("*.compo") if "lib" not in p.parts)


def test_every_layer_kind_has_a_shape_rule_and_an_implementation() -> None:
    kinds = {k.name for k in registry.kinds("layer")}
    assert kinds - set(RULES) == set()
    assert kinds - set(IMPLS) == set()


@pytest.mark.parametrize("path", SHIPPED)
def test_members_produce_the_inferred_shapes(path: str) -> None:
    p = program(path)
    bank = p.bank.eval()
    gen = torch.Generator().manual_seed(0)
    world = p.worlds[0]
    pol = p.policy(world)
    if not pol.order:
        pytest.skip("no policy modules")
    obs = random_obs(p, world.name, 2, gen)
    shapes = p.compilation.need_shapes()
    outputs: dict[str, torch.Tensor] = {}
    for fam in pol.order:
        part = pol.part(fam)
        member = shapes.families[fam].member(part.value)
        ins = [gather_input(pl, obs, outputs, shapes, bank.embeddings) for pl in pol.plans[fam]]
        env = {n: x.permute(0, 3, 1, 2) if sp else x for n, x, sp in zip(part.input_names, ins, part.spatial_in,
                                                                           strict=True)}
        x = env[part.input_names[0]]
        for i, layer in enumerate(part.layers):
            x = layer(x, env)
            want = member.layers[i + 1] if i + 1 < len(member.layers) else member.out
            got = tuple(x.shape[1:])
            if x.dim() == 4:  # NCHW inside a module, HxWxC at compile time
                got = (got[1], got[2], got[0])
            assert got == want, f"{part.name} layer {i} ({type(layer).__name__})"
        outputs[fam] = part(ins)
        assert tuple(outputs[fam].shape[1:]) == member.out, part.name


def test_every_submodule_records_its_spec_span() -> None:
    p = program("specs/modular/reach_colors.compo")
    for name, m in p.bank.members.items():
        assert m.span is not None and m.span.file.endswith("reach_colors.compo"), name
        for layer in m.layers:
            assert layer.span is not None and Path(layer.span.file).name == "modules.compo"


def test_spatial_softmax_gives_each_channels_expected_pixel_position() -> None:
    from compodsl.lower.layers import SpatialSoftmax

    h, w = 4, 5
    layer = SpatialSoftmax(h, w)
    x = torch.full((1, 2, h, w), -1e4)
    x[0, 0, 1, 3] = 0.0  # channel 0 peaks at row 1, column 3
    x[0, 1, 3, 0] = 0.0  # channel 1 at row 3, column 0
    out = layer(x, {})
    cols, rows = torch.linspace(-1, 1, w), torch.linspace(-1, 1, h)
    assert torch.allclose(out, torch.tensor([[cols[3], cols[0], rows[1], rows[3]]]), atol=1e-6)
    # a uniform map's expectation is the image centre
    assert torch.allclose(layer(torch.zeros(1, 3, h, w), {}), torch.zeros(1, 6), atol=1e-6)
    # equal to the elementwise definition on random maps, channels_last input included
    r = torch.randn(3, 2, h, w, generator=torch.Generator().manual_seed(0))
    p = torch.softmax(r.flatten(2), dim=-1)
    want = torch.cat([(p * cols.repeat(h)).sum(-1), (p * rows.repeat_interleave(w)).sum(-1)], dim=-1)
    assert torch.allclose(layer(r, {}), want, atol=1e-6)
    assert torch.allclose(layer(r.contiguous(memory_format=torch.channels_last), {}), want, atol=1e-6)
    # the channels_last path's gradient equals the plain one's and keeps the layout
    plain = r.clone().requires_grad_()
    cl = r.contiguous(memory_format=torch.channels_last).requires_grad_()
    (g_plain,) = torch.autograd.grad(layer(plain, {}).square().sum(), plain)
    (g_cl,) = torch.autograd.grad(layer(cl, {}).square().sum(), cl)
    assert torch.allclose(g_cl, g_plain, atol=1e-7)
    assert g_cl.is_contiguous(memory_format=torch.channels_last)


def test_spatial_softmax_gradients_in_every_layout_and_precision() -> None:
    """The hand-written backward (`_SpatialSoftmax`): gradcheck in float64; bfloat16
    channels_last maps (the image bank's training precision) give float32 points
    close to the float64 ones and a gradient in the input's layout and dtype;
    under autocast the points stay float32."""
    from compodsl.lower.layers import SpatialSoftmax

    h, w = 5, 6
    layer = SpatialSoftmax(h, w)
    r = torch.randn(2, 3, h, w, generator=torch.Generator().manual_seed(1), dtype=torch.float64)
    for x in (r.clone(), r.contiguous(memory_format=torch.channels_last)):
        assert torch.autograd.gradcheck(lambda t: layer(t, {}), (x.requires_grad_(),))
    ref = r.clone().requires_grad_()
    g = torch.randn(2, 6, dtype=torch.float64, generator=torch.Generator().manual_seed(2))
    (layer(ref, {}) * g).sum().backward()
    low = r.to(torch.bfloat16).contiguous(memory_format=torch.channels_last).requires_grad_()
    out = layer(low, {})
    assert out.dtype == torch.float32
    assert torch.allclose(out.double(), layer(r.to(torch.bfloat16).double(), {}), atol=1e-5)
    (out * g.float()).sum().backward()
    assert low.grad is not None and low.grad.dtype == torch.bfloat16
    assert low.grad.is_contiguous(memory_format=torch.channels_last)
    assert ref.grad is not None and torch.allclose(low.grad.double(), ref.grad, atol=0.02)
    with torch.autocast("cpu", dtype=torch.bfloat16):
        assert layer(r.float(), {}).dtype == torch.float32
