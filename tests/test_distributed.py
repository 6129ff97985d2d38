"""Teachers and students beyond one process: FSDP2 (``fully_shard``) teachers and students, DDP students, and what the
wrapper agrees across ranks (the first-batches range decision, ``contrast_norm="batch"``), plus teacher maps a user
brings (``hs(rgb, teacher_maps=...)``).

The multi-process cases run once, in one pair of gloo processes on the CPU (:func:`ranks`, one spawn for every case:
starting processes is what costs), each case on its half of the batch; every test then compares one case with one
process on the whole batch, tiny DINOv3-style timm ViTs in float64.
"""

from __future__ import annotations

import datetime
import os
import re
import sys
import traceback

import pytest
import torch
import torch.distributed as dist
import torch.multiprocessing as mp
from _ddp_pair import build
from torch import nn
from torch.nn.parallel import DistributedDataParallel

from thermo_distill import functional as F
from thermo_distill._distributed import global_bounds, global_extremum, group_size, is_sharded
from thermo_distill.supervision import HierarchicalSupervision

WORLD = 2
STEPS = 2
SIZE = (32, 48)

needs_gloo = pytest.mark.skipif(
    not dist.is_available() or sys.platform == "win32", reason="needs torch.distributed with gloo"
)


def batch(step: int) -> tuple[torch.Tensor, torch.Tensor]:
    gen = torch.Generator().manual_seed(100 + step)
    thermal = torch.rand(2 * WORLD, 3, *SIZE, generator=gen, dtype=torch.float64)
    rgb = torch.rand(2 * WORLD, 3, *SIZE, generator=gen, dtype=torch.float64) * 255
    # contrasts that differ a lot across the batch, so that a per-rank min-max ("batch") would be visibly wrong
    rgb[0] = rgb[0] * 0.2 + 100
    return thermal, rgb


def _full(t: torch.Tensor) -> torch.Tensor:
    return t.full_tensor() if hasattr(t, "full_tensor") else t


def train(student: nn.Module, hs: HierarchicalSupervision, part: slice, *, call=None, hs_call=None, explicit=False):
    """The user's loop: a task loss on the prediction plus the alignment loss, SGD over both parameter sets; the
    losses (averaged over the ranks) and the gradients of the last step (whole tensors, also of FSDP2 shards)."""
    call, hs_call = call or student, hs_call or hs
    optimizer = torch.optim.SGD([*student.parameters(), *hs.parameters()], lr=0.1)
    losses = []
    for step in range(STEPS):
        thermal, rgb = batch(step)
        if explicit:  # the explicit path: the student's own intermediates
            pred, maps = call.forward_intermediates(thermal[part], indices=list(hs.layers))
            out = hs_call(rgb[part], student_maps=maps)
        else:
            pred = call(thermal[part])
            out = hs_call(rgb[part])
        loss = pred.square().mean() + out.loss
        optimizer.zero_grad()
        loss.backward()
        value = out.loss.detach().clone()
        if dist.is_initialized():
            dist.all_reduce(value)
            value /= WORLD
        losses.append(value)
        if step < STEPS - 1:
            optimizer.step()
    grads = {f"student.{n}": _full(p.grad).clone() for n, p in student.named_parameters()}
    grads.update({f"hs.{n}": _full(p.grad).clone() for n, p in hs.named_parameters()})
    return torch.stack(losses), grads


def shard(model: nn.Module) -> nn.Module:
    """FSDP2 as dinov3 shards its teacher: one unit per block, then the root, resharded after every forward."""
    from torch.distributed.fsdp import fully_shard

    for block in model.blocks:
        fully_shard(block, reshard_after_forward=True)
    fully_shard(model, reshard_after_forward=True)
    return model


def _refuse_to_run(*_) -> None:
    raise AssertionError("the teacher ran although teacher_maps were given")


# ------------------------------------------------------------------------------------------------------------------
# The cases, run on every rank (rank 0 returns the result, every rank its error message for the agreement cases).
def case_ddp_student(rank, part):
    teacher, student = build()
    ddp = DistributedDataParallel(student)
    hs = HierarchicalSupervision(teacher, ddp)
    return train(student, hs, part, call=ddp, hs_call=DistributedDataParallel(hs))


def case_sharded_teacher_ddp_student(rank, part):
    teacher, student = build()
    shard(teacher)
    ddp = DistributedDataParallel(student)
    hs = HierarchicalSupervision(teacher, ddp)
    return train(student, hs, part, call=ddp, hs_call=DistributedDataParallel(hs))


def case_fsdp_student_hooks(rank, part):
    teacher, student = build()
    shard(student)
    hs = HierarchicalSupervision(teacher, student)
    return train(student, hs, part, hs_call=DistributedDataParallel(hs))


def case_fsdp_student_explicit(rank, part):
    from torch.distributed.fsdp import register_fsdp_forward_method

    teacher, student = build()
    shard(student)
    register_fsdp_forward_method(student, "forward_intermediates")  # else its parameters are shards in there
    hs = HierarchicalSupervision(teacher, student, capture=False)
    return train(student, hs, part, hs_call=DistributedDataParallel(hs), explicit=True)


def case_token_norm(rank, part):
    teacher, student = build()
    shard(teacher)
    shard(student)
    hs = HierarchicalSupervision(teacher, student, token_norm=True)
    return train(student, hs, part, hs_call=DistributedDataParallel(hs))


def case_token_norm_explicit_sharded(rank, part):
    """Tokens passed explicitly cannot get the final norm of a sharded student outside its forward: a clear error."""
    teacher, student = build()
    shard(student)
    hs = HierarchicalSupervision(teacher, student, token_norm=True, capture=False)
    thermal, rgb = batch(0)
    tokens = torch.randn(2, 5 + 2 * 3, 16, dtype=torch.float64)
    try:
        hs(rgb[part], student_maps=[tokens, tokens])
    except ValueError as error:
        return str(error)
    return "no error"


def case_contrast_batch(rank, part):
    teacher, student = build()
    ddp = DistributedDataParallel(student)
    hs = HierarchicalSupervision(teacher, ddp, contrast_norm="batch")
    return train(student, hs, part, call=ddp, hs_call=DistributedDataParallel(hs))


def case_confidence_gradient(rank, part):
    """luminance_confidence(contrast_norm="batch") differentiated over the global batch: each rank's rgb gradient."""
    _, rgb = batch(0)
    rgb = rgb[part].clone().requires_grad_(True)
    weights = torch.arange(1.0, 2 * WORLD + 1, dtype=torch.float64)[part]
    (F.luminance_confidence(rgb, contrast_norm="batch") * weights).sum().backward()
    grads = [torch.empty_like(rgb.grad) for _ in range(WORLD)]
    dist.all_gather(grads, rgb.grad)
    return torch.cat(grads)


def case_teacher_maps(rank, part):
    """A sharded teacher run by the user (its registered forward_intermediates), its maps handed to the wrapper."""
    from torch.distributed.fsdp import register_fsdp_forward_method

    teacher, student = build()
    shard(teacher)
    register_fsdp_forward_method(teacher, "forward_intermediates")
    ddp = DistributedDataParallel(student)
    hs = HierarchicalSupervision(teacher, ddp)
    teacher.register_forward_pre_hook(_refuse_to_run)
    hs_ddp = DistributedDataParallel(hs)

    def hs_call(rgb):
        with torch.no_grad():
            maps = teacher.forward_intermediates(
                hs.teacher_input(rgb), indices=list(hs.teacher_layers), intermediates_only=True
            )
        return hs_ddp(rgb, teacher_maps=maps)

    return train(student, hs, part, call=ddp, hs_call=hs_call)


def _range_calls(hs: HierarchicalSupervision, student: nn.Module, rgbs: list[torch.Tensor]) -> str:
    try:
        for rgb in rgbs:
            student(torch.rand(rgb.shape[0], 3, *SIZE, dtype=torch.float64))
            hs(rgb)
    except ValueError as error:
        return str(error)
    return "went on"


def case_range_dark_on_one_rank(rank, part):
    """Rank 1's first batches are near-black, rank 0's are bright: the global batches settle it, both go on."""
    teacher, student = build()
    hs = HierarchicalSupervision(teacher, student)
    gen = torch.Generator().manual_seed(rank)
    level = 255.0 if rank == 0 else 2.0
    return _range_calls(hs, student, [torch.rand(2, 3, *SIZE, generator=gen, dtype=torch.float64) * level] * 9)


def case_range_wrong_on_one_rank(rank, part):
    """Rank 0's first batch is out of the declared range, rank 1's is not: both raise the same message."""
    teacher, student = build()
    hs = HierarchicalSupervision(teacher, student)
    gen = torch.Generator().manual_seed(rank)
    level = 400.0 if rank == 0 else 255.0
    return _range_calls(hs, student, [torch.rand(2, 3, *SIZE, generator=gen, dtype=torch.float64) * level] * 2)


def case_app_shard_teacher(rank, part):
    """The application's --shard-teacher (rgbhs.build.shard_teacher) with a DDP student: one process's loss."""
    import argparse

    from torch.distributed.fsdp import FSDPModule

    from rgbhs.build import shard_teacher

    teacher, student = build()
    args = argparse.Namespace(shard_teacher=True, teacher_dtype="float32", explicit=["shard_teacher"])
    shard_teacher(args, teacher, torch.device("cpu"))
    assert isinstance(teacher, FSDPModule) and all(isinstance(b, FSDPModule) for b in teacher.blocks)
    # registered: a method other than forward gathers the parameters too (no random input: the projectors made
    # below take their initial weights from the global generator, as the reference's)
    with torch.no_grad():
        teacher.forward_intermediates(torch.zeros(1, 3, *SIZE, dtype=torch.float64), intermediates_only=True)
    ddp = DistributedDataParallel(student)
    hs = HierarchicalSupervision(teacher, ddp).to("cpu")  # .to() reaches the sharded teacher as well
    return train(student, hs, part, call=ddp, hs_call=DistributedDataParallel(hs))


CASES = {name[len("case_") :]: fn for name, fn in globals().items() if name.startswith("case_")}


def _worker(rank: int, init_file: str, out_dir: str) -> None:
    torch.set_num_threads(1)
    dist.init_process_group(
        "gloo", init_method=f"file://{init_file}", rank=rank, world_size=WORLD, timeout=datetime.timedelta(seconds=60)
    )
    results = {}
    try:
        part = slice(2 * rank, 2 * rank + 2)
        for name, case in CASES.items():
            try:
                results[name] = ("ok", case(rank, part))
            except Exception:  # recorded: the test of this case fails with it, the others still run
                results[name] = ("error", traceback.format_exc())
            dist.barrier()
    finally:
        torch.save(results, os.path.join(out_dir, f"rank{rank}.pt"))
        dist.destroy_process_group()


@pytest.fixture(scope="module")
def ranks(tmp_path_factory):
    """Every case's result on each rank: ``ranks[r][name]``."""
    os.environ.setdefault("GLOO_SOCKET_IFNAME", "lo")
    tmp = tmp_path_factory.mktemp("gloo")
    mp.spawn(_worker, args=(str(tmp / "init"), str(tmp)), nprocs=WORLD, join=True)
    return [torch.load(tmp / f"rank{r}.pt", weights_only=False) for r in range(WORLD)]


def result(ranks, name: str, rank: int = 0):
    status, value = ranks[rank][name]
    assert status == "ok", f"case {name} raised on rank {rank}:\n{value}"
    return value


def reference(**options):
    """One process on the whole batch."""
    teacher, student = build()
    hs = HierarchicalSupervision(teacher, student, **options)
    try:
        return train(student, hs, slice(None), explicit=not options.get("capture", True))
    finally:
        hs.remove()


def assert_same(got, expected) -> None:
    (losses, grads), (ref_losses, ref_grads) = got, expected
    torch.testing.assert_close(losses, ref_losses, rtol=1e-10, atol=1e-12)
    assert grads.keys() == ref_grads.keys() and any(k.startswith("hs.projectors") for k in grads)
    for name, grad in ref_grads.items():
        torch.testing.assert_close(grads[name], grad, rtol=1e-8, atol=1e-11, msg=name)


slow_gloo = [pytest.mark.slow, needs_gloo]


@pytest.mark.parametrize(
    "name",
    ["ddp_student", "sharded_teacher_ddp_student", "fsdp_student_hooks", "fsdp_student_explicit"],
)
@pytest.mark.slow
@needs_gloo
def test_two_ranks_equal_one_process(ranks, name):
    """FSDP2 teacher (per block + root, reshard after forward), FSDP2 student on the hooks and on the explicit path,
    DDP student: loss and gradients of one process on the whole batch."""
    assert_same(result(ranks, name), reference(capture=name != "fsdp_student_explicit"))


@pytest.mark.slow
@needs_gloo
def test_application_shard_teacher_equals_one_process(ranks):
    assert_same(result(ranks, "app_shard_teacher"), reference())


@pytest.mark.slow
@needs_gloo
def test_token_norm_with_sharded_teacher_and_student(ranks):
    # on the old code: "aten.native_layer_norm.default got mixed torch.Tensor and DTensor" (norm after the forward)
    assert_same(result(ranks, "token_norm"), reference(token_norm=True))


@pytest.mark.slow
@needs_gloo
def test_token_norm_of_explicit_tokens_of_a_sharded_model_is_refused_clearly(ranks):
    message = result(ranks, "token_norm_explicit_sharded")
    assert "holds FSDP2-sharded parameters (DTensors) outside its forward" in message
    assert "token_norm=False" in message and "forward_intermediates(norm=True)" in message


@pytest.mark.slow
@needs_gloo
def test_contrast_norm_batch_is_over_the_global_batch(ranks):
    # on the old code each rank min-maxed its own half: the loss 5 % off
    assert_same(result(ranks, "contrast_batch"), reference(contrast_norm="batch"))


@pytest.mark.slow
@needs_gloo
def test_confidence_gradient_over_the_global_batch(ranks):
    _, rgb = batch(0)
    rgb = rgb.clone().requires_grad_(True)
    weights = torch.arange(1.0, 2 * WORLD + 1, dtype=torch.float64)
    (F.luminance_confidence(rgb, contrast_norm="batch") * weights).sum().backward()
    assert rgb.grad.abs().max() > 0
    torch.testing.assert_close(result(ranks, "confidence_gradient"), rgb.grad, rtol=1e-10, atol=1e-14)


@pytest.mark.slow
@needs_gloo
def test_teacher_maps_from_a_sharded_teacher(ranks):
    assert_same(result(ranks, "teacher_maps"), reference())


@pytest.mark.slow
@needs_gloo
def test_range_decision_is_the_same_on_every_rank(ranks):
    # near-black batches on rank 1 only: the global batch is in range, so both go on (old code: rank 1 raised alone)
    assert [result(ranks, "range_dark_on_one_rank", r) for r in range(WORLD)] == ["went on"] * WORLD
    # out of range on rank 0 only: both ranks stop, with the same message (old code: rank 1 went on alone)
    messages = [result(ranks, "range_wrong_on_one_rank", r) for r in range(WORLD)]
    assert messages[0] == messages[1] and "pass the white level of the data as max_value" in messages[0]


# ------------------------------------------------------------------------------------------------------------------
# One process: teacher_maps=, and the distributed helpers without a process group.
@pytest.fixture
def pair():
    teacher, student = build()
    hs = HierarchicalSupervision(teacher, student)
    yield teacher, student, hs
    hs.remove()


def _teacher_maps(teacher, hs, rgb, **kw):
    with torch.no_grad():
        return teacher.forward_intermediates(
            hs.teacher_input(rgb), indices=list(hs.teacher_layers), intermediates_only=True, **kw
        )


def test_teacher_maps_give_the_hook_path_loss_without_running_the_teacher(pair):
    teacher, student, hs = pair
    thermal, rgb = batch(0)
    student(thermal)
    expected = hs(rgb)
    maps = _teacher_maps(teacher, hs, rgb)
    handle = teacher.register_forward_pre_hook(_refuse_to_run)
    student(thermal)
    got = hs(rgb, teacher_maps=maps)
    handle.remove()
    torch.testing.assert_close(got.loss, expected.loss, rtol=1e-12, atol=0)
    torch.testing.assert_close(got.confidence, expected.confidence)  # rgb still gives the confidence
    # tokens (with their prefix) are converted as student maps are
    tokens = _teacher_maps(teacher, hs, rgb, output_fmt="NLC", return_prefix_tokens=False)
    student(thermal)
    torch.testing.assert_close(hs(rgb, teacher_maps=tokens).loss, expected.loss, rtol=1e-12, atol=0)


def test_teacher_maps_are_checked(pair):
    teacher, student, hs = pair
    thermal, rgb = batch(0)
    maps = _teacher_maps(teacher, hs, rgb)
    tokens = _teacher_maps(teacher, hs, rgb, output_fmt="NLC")
    cases = [
        (maps[:1], ValueError, "teacher_maps: expected 2 outputs, one per entry of layers [0, 1]"),
        ([m.long() for m in maps], ValueError, "teacher_maps[0] has dtype torch.int64; teacher maps must be floating"),
        ([m[:2] for m in maps], ValueError, "teacher_maps[0] has batch 2 but rgb and the student maps have batch 4"),
        ([m[:, :8] for m in maps], ValueError, "layer 0 (teacher block 0) outputs 8 channels, but the wrapper"),
        ([t[..., :8] for t in tokens], ValueError, "layer 0 (teacher block 0) outputs 8 channels, but the wrapper was"),
        (maps[0], TypeError, "teacher_maps must be a sequence of tensors, one per entry of hs.teacher_layers"),
    ]
    for bad, kind, message in cases:
        student(thermal)
        with pytest.raises(kind, match=re.escape(message)):
            hs(rgb, teacher_maps=bad)
        hs.clear()


def test_teacher_maps_do_not_carry_gradients_to_the_teacher(pair):
    teacher, student, hs = pair
    thermal, rgb = batch(0)
    maps = [m.clone().requires_grad_(True) for m in _teacher_maps(teacher, hs, rgb)]
    student(thermal)
    hs(rgb, teacher_maps=maps).loss.backward()
    assert all(m.grad is None for m in maps)


def test_without_a_process_group_nothing_is_reduced():
    x = torch.tensor([0.3, 0.1, 0.7], dtype=torch.float64, requires_grad=True)
    assert group_size() == 1 and global_bounds(-1.0, 2.0, x) == (-1.0, 2.0)
    global_extremum(x, largest=True).backward()
    assert x.grad.tolist() == [0.0, 0.0, 1.0]
    assert not is_sharded(nn.Linear(2, 2))
    with pytest.raises(ValueError, match="group must be 'world' .*, None .* or a torch.distributed.ProcessGroup"):
        F.luminance_confidence(torch.rand(2, 3, 4, 4), contrast_norm="batch", group="local")
    # group=None: this batch alone, as without a process group
    rgb = torch.rand(2, 3, 4, 4) * 255
    alone = F.luminance_confidence(rgb, contrast_norm="batch", group=None)
    torch.testing.assert_close(alone, F.luminance_confidence(rgb, contrast_norm="batch"))


def test_application_shard_teacher_flag(monkeypatch):
    import argparse

    from rgbhs import build as app_build
    from rgbhs import cli

    parser = cli.build_parser()
    args = cli.resolve_args(parser.parse_args(["--synthetic", "--shard-teacher"]))
    assert args.shard_teacher is True and cli.resolve_args(parser.parse_args(["--synthetic"])).shard_teacher is False
    with pytest.raises(ValueError, match="--shard-teacher with --no-distill: there is no teacher to shard"):
        cli.resolve_args(parser.parse_args(["--synthetic", "--no-distill", "--shard-teacher"]))
    teacher, _ = build()
    with pytest.raises(ValueError, match="--shard-teacher shards the teacher over the ranks of a torchrun launch"):
        app_build.shard_teacher(args, teacher, torch.device("cpu"))
    # the dtype: bfloat16 on CUDA unless --teacher-dtype was given; the teacher's own on the CPU
    cuda, cpu = torch.device("cuda", 0), torch.device("cpu")
    plain = argparse.Namespace(teacher_dtype="float32", explicit=["shard_teacher"])
    given = argparse.Namespace(teacher_dtype="float16", explicit=["shard_teacher", "teacher_dtype"])
    assert app_build.sharded_teacher_dtype(plain, cpu) is None
    assert app_build.sharded_teacher_dtype(given, cuda) == torch.float16
    monkeypatch.setattr(app_build, "device_supports_bf16", lambda device_type: True)  # a CUDA card with bfloat16
    assert app_build.sharded_teacher_dtype(plain, cuda) == torch.bfloat16
    monkeypatch.setattr(app_build, "device_supports_bf16", lambda device_type: device_type == "cpu")  # without
    assert app_build.sharded_teacher_dtype(plain, cuda) is None
