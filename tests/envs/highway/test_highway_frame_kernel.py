"""The fused C++ frame kernel agrees with the torch reference ``simulate``, and is chosen safely.

Each comparison starts both kernels from the same state (the torch result of the previous
step), so a difference cannot accumulate; float64 must agree to ~1e-12 relative and in
every discrete field (lanes, targets, crashes, pending impacts). Both C++ paths are checked:
the scalar one and, for float64 on a CPU with AVX2/AVX-512, the SIMD one (scenes as vector
lanes, glibc's libmvec: <= 4 ulp per transcendental call instead of libm's < 1, which leaves
the 1e-12 tolerance with two orders of magnitude to spare).
"""
from __future__ import annotations

import math
import os
import platform
import subprocess
import sys
from dataclasses import fields, replace

import pytest
import torch
from tensordict import TensorDict
from torchrl.envs.utils import step_mdp

from torchrl_srpo.envs.highway import simulator as sim
from torchrl_srpo.envs.highway import frame_kernel
from torchrl_srpo.envs.highway.config import HighwayAdversaryConfig, HighwayConfig
from torchrl_srpo.envs.highway.batched import BatchedHighwayEnv, _resolve_kernel

FRAMES, DT, LANES = 15, 1 / 15, 4


def _compare(reference: sim.HighwayScenes, ours: sim.HighwayScenes, rtol: float, atol: float) -> float:
    """Assert the two states agree; return the largest relative difference of the float fields."""
    largest = 0.0
    for f in fields(reference):
        expected, actual = getattr(reference, f.name), getattr(ours, f.name)
        assert actual.dtype == expected.dtype and actual.shape == expected.shape, f.name
        if expected.dtype in (torch.bool, torch.int64):
            mismatched = (expected != actual).nonzero()
            assert mismatched.numel() == 0, f"{f.name} differs at {mismatched[:5].tolist()}"
        else:
            torch.testing.assert_close(actual, expected, rtol=rtol, atol=atol, msg=f.name)
            relative = ((actual - expected).abs() / expected.abs().clamp(min=1.0)).max().item()
            largest = max(largest, relative)
    return largest


def _both(scenes, acceleration, steering, **kwargs):
    """The torch reference and the C++ kernel's default path (SIMD for float64 where the CPU has
    it); the scalar path is checked against the reference on the way, to the same tolerance."""
    reference = sim.simulate(scenes, acceleration, steering, **kwargs)
    if scenes.x.dtype == torch.float64:
        _compare(reference, frame_kernel.simulate_cpp(scenes, acceleration, steering, simd=False, **kwargs),
                 rtol=1e-12, atol=1e-12)
    return reference, frame_kernel.simulate_cpp(scenes, acceleration, steering, **kwargs)


def _noise(generator, draws, scenes, scale=(1.0, 0.2)):
    std = torch.tensor(scale, dtype=scenes.x.dtype)
    return torch.randn((draws, *scenes.x.shape, 2), generator=generator, dtype=scenes.x.dtype) * std


@pytest.mark.parametrize("adversarial", [False, True])
@pytest.mark.parametrize("vehicles", [8, 20])
def test_cpp_kernel_matches_torch_on_random_scenes(vehicles, adversarial):
    generator = torch.Generator().manual_seed(vehicles + adversarial)
    batch = 96
    scenes = sim.spawn_scenes(batch, lanes_count=LANES, vehicles_count=vehicles, vehicles_density=1.0,
                              ego_spacing=2.0, generator=generator, dtype=torch.float64)
    events = dict.fromkeys(("lane_changes", "aborts", "traffic_crashes", "off_road_ego", "crashed_ego"), 0)
    largest = 0.0
    for step in range(10):
        acceleration = torch.rand(batch, generator=generator, dtype=torch.float64) * 10 - 5
        # half the scenes steer hard (off-road ego), half gently
        steering = (torch.rand(batch, generator=generator, dtype=torch.float64) * 2 - 1) * 0.3
        steering[: batch // 2] *= 0.05
        draws = sim.noise_draw_count(FRAMES, True)
        noise = _noise(generator, draws, scenes) if adversarial else None
        reference, ours = _both(scenes, acceleration, steering, frames=FRAMES, dt=DT, lanes_count=LANES,
                                adversarial=adversarial, noise_draws=noise)
        largest = max(largest, _compare(reference, ours, rtol=1e-12, atol=1e-12))
        starting = (reference.target_lane != reference.lane) & ~(scenes.target_lane != scenes.lane)
        events["lane_changes"] += int(starting[:, 1:].sum())
        events["aborts"] += int(((scenes.target_lane != scenes.lane) & (reference.target_lane != scenes.target_lane)
                                 & (reference.target_lane == reference.lane))[:, 1:].sum())
        events["traffic_crashes"] += int((reference.crashed & ~scenes.crashed)[:, 1:].sum())
        events["off_road_ego"] += int((~sim.on_road(reference)).sum())
        events["crashed_ego"] += int(reference.crashed[:, 0].sum())
        scenes = reference
    assert largest < 1e-12
    for name in ("lane_changes", "traffic_crashes", "off_road_ego", "crashed_ego"):
        assert events[name] > 0, (name, events)


def _staged_collisions(batch: int) -> sim.HighwayScenes:
    """``test_staged_traffic_collisions_match_highway_env``'s pile-up, plus a lane change."""
    scenes = sim.spawn_scenes(batch, lanes_count=LANES, vehicles_count=5, vehicles_density=1.0, ego_spacing=2.0,
                              generator=torch.Generator().manual_seed(0), dtype=torch.float64)
    x, y, speed, heading = scenes.x.clone(), scenes.y.clone(), scenes.speed.clone(), scenes.heading.clone()
    for scene in range(batch):
        base = 300.0 + 7.0 * scene
        placements = [(0.0, 0.0, 25.0), (base, 4.0, 20.0), (base + 5.2, 4.0, 10.0), (base + 2.0, 6.6, 15.0),
                      (base + 60, 8.0, 30.0), (base + 40, 12.0, 22.0)]
        for vehicle, (px, py, v) in enumerate(placements):
            x[scene, vehicle], y[scene, vehicle], speed[scene, vehicle] = px, py, v
        heading[scene, 1:] = 0.05 * (scene % 3 - 1)
    lane = sim.closest_lane(x, y, heading, LANES)
    target_lane = lane.clone()
    target_lane[:, 5] = 2  # vehicle 5 changes from lane 3 to lane 2
    return replace(scenes, x=x, y=y, speed=speed, heading=heading, lane=lane, target_lane=target_lane)


def _staged_abort(batch: int) -> sim.HighwayScenes:
    """Vehicle 1 changes into lane 1 while vehicle 2, just ahead, changes into it from lane 2:
    vehicle 1 aborts; vehicle 3 (behind, also heading to lane 1) sees vehicle 1's new target."""
    scenes = sim.spawn_scenes(batch, lanes_count=LANES, vehicles_count=3, vehicles_density=1.0, ego_spacing=2.0,
                              generator=torch.Generator().manual_seed(1), dtype=torch.float64)
    gap = torch.linspace(6.0, 60.0, batch, dtype=torch.float64)
    x = torch.stack((torch.zeros_like(gap), 100.0 + 0 * gap, 100.0 + gap, 90.0 + 0 * gap), dim=1)
    y = torch.tensor([12.0, 0.0, 8.0, 8.0], dtype=torch.float64).expand(batch, 4).clone()
    speed = torch.tensor([25.0, 25.0, 22.0, 24.0], dtype=torch.float64).expand(batch, 4).clone()
    lane = torch.tensor([3, 0, 2, 2]).expand(batch, 4).clone()
    target_lane = torch.tensor([3, 1, 1, 1]).expand(batch, 4).clone()
    return replace(scenes, x=x, y=y, speed=speed, lane=lane, target_lane=target_lane,
                   heading=torch.zeros_like(x), crashed=torch.zeros_like(scenes.crashed))


def _staged_ties(batch: int) -> sim.HighwayScenes:
    """Vehicles at the same x (in one lane, in adjacent lanes, between lanes): the neighbour
    search's tie rules (front: largest index; rear: smallest), with MOBIL due for everyone."""
    scenes = sim.spawn_scenes(batch, lanes_count=LANES, vehicles_count=6, vehicles_density=1.0, ego_spacing=2.0,
                              generator=torch.Generator().manual_seed(2), dtype=torch.float64)
    shift = torch.arange(batch, dtype=torch.float64).unsqueeze(1) * 3.0
    x = torch.tensor([0.0, 100.0, 100.0, 80.0, 100.0, 120.0, 80.0], dtype=torch.float64) + shift
    x[:, 0] = 0.0
    y = torch.tensor([0.0, 4.0, 4.0, 4.0, 8.0, 6.0, 12.0], dtype=torch.float64).expand(batch, 7).clone()
    speed = torch.tensor([25.0, 22.0, 16.0, 26.0, 22.0, 21.0, 26.0], dtype=torch.float64).expand(batch, 7).clone()
    heading = torch.zeros_like(x)
    lane = sim.closest_lane(x, y, heading, LANES)
    timer = torch.full_like(x, 1.5)
    return replace(scenes, x=x, y=y, speed=speed, heading=heading, lane=lane, target_lane=lane.clone(), timer=timer,
                   target_speed=torch.full_like(x, 28.0), crashed=torch.zeros_like(scenes.crashed))


@pytest.mark.parametrize("adversarial", [False, True])
def test_cpp_kernel_matches_torch_frame_by_frame_on_staged_scenes(adversarial):
    generator = torch.Generator().manual_seed(5)
    impacts = crashes = aborts = 0
    for scenes in (_staged_collisions(6), _staged_abort(8), _staged_ties(4)):
        batch = scenes.batch_size
        before = scenes
        for frame in range(FRAMES):
            noise = _noise(generator, 1, scenes) if adversarial else None
            zero = torch.zeros(batch, dtype=torch.float64)
            reference, ours = _both(scenes, zero, zero, frames=1, dt=DT, lanes_count=LANES,
                                    adversarial=adversarial, noise_draws=noise)
            _compare(reference, ours, rtol=1e-12, atol=1e-12)
            impacts += int(reference.has_impact.sum())
            crashes += int((reference.crashed & ~scenes.crashed).sum())
            if frame == 0 and scenes.num_vehicles == 4:
                aborts += int((reference.target_lane[:, 1] == 0).sum())
            scenes = reference
        assert not torch.equal(before.x, scenes.x)
    assert impacts >= 4 and crashes >= 8
    assert 0 < aborts < 8  # the abort rule fires for the short gaps only


def test_policy_step_noise_and_float32():
    generator = torch.Generator().manual_seed(9)
    for dtype in (torch.float64, torch.float32):
        scenes = sim.spawn_scenes(64, lanes_count=3, vehicles_count=10, vehicles_density=1.0, ego_spacing=2.0,
                                  generator=generator, dtype=dtype)
        for _ in range(4):
            noise = _noise(generator, sim.noise_draw_count(5, False), scenes)
            zero = torch.zeros(64, dtype=dtype)
            reference, ours = _both(scenes, zero, zero + 0.01, frames=5, dt=0.2, lanes_count=3, adversarial=True,
                                    noise_draws=noise, resample_every_frame=False)
            if dtype == torch.float64:
                _compare(reference, ours, rtol=1e-12, atol=1e-12)
            else:  # float32: the same decisions, positions within float32 rounding of 1-2 km
                assert torch.equal(reference.lane, ours.lane) and torch.equal(reference.crashed, ours.crashed)
                torch.testing.assert_close(ours.x, reference.x, rtol=1e-5, atol=1e-2)
                torch.testing.assert_close(ours.speed, reference.speed, rtol=1e-4, atol=1e-3)
            scenes = reference


def _rollout(env: BatchedHighwayEnv, steps: int) -> list[TensorDict]:
    generator = torch.Generator().manual_seed(0)
    td = env.reset()
    outputs = []
    for _ in range(steps):
        action = torch.rand(env.batch_size[0], 2, generator=generator) * 2 - 1
        action[:, 1] *= 0.1
        td = env.step(td.set("action", action))
        outputs.append(td["next"].clone())
        td = step_mdp(td)
    return outputs


@pytest.mark.parametrize("resampling", ["frame", "policy_step"])
def test_env_kernels_give_the_same_episodes_for_the_same_seed(resampling):
    config = HighwayConfig(adversary=HighwayAdversaryConfig(noise_resampling=resampling))
    torch_env = BatchedHighwayEnv(config, batch_size=16, adversarial=True, seed=4, kernel="torch")
    cpp_env = BatchedHighwayEnv(config, batch_size=16, adversarial=True, seed=4, kernel="cpp")
    assert (torch_env.kernel, cpp_env.kernel) == ("torch", "cpp")
    for expected, actual in zip(_rollout(torch_env, 4), _rollout(cpp_env, 4)):
        for key in expected.keys(True, True):
            torch.testing.assert_close(actual[key], expected[key], rtol=1e-5, atol=1e-4, msg=str(key))
    _compare(torch_env.scenes, cpp_env.scenes, rtol=1e-9, atol=1e-9)


def test_threads_split_the_scenes_without_changing_the_result():
    generator = torch.Generator().manual_seed(3)
    scenes = sim.spawn_scenes(37, lanes_count=LANES, vehicles_count=8, vehicles_density=1.0, ego_spacing=2.0,
                              generator=generator, dtype=torch.float64)
    noise = _noise(generator, FRAMES, scenes)
    steering = torch.linspace(-0.2, 0.2, 37, dtype=torch.float64)
    kwargs = dict(frames=FRAMES, dt=DT, lanes_count=LANES, adversarial=True, noise_draws=noise)
    single = frame_kernel.simulate_cpp(scenes, steering, steering, **kwargs)
    for threads in (2, 3, 64):
        split = frame_kernel.simulate_cpp(scenes, steering, steering, threads=threads, **kwargs)
        _compare(single, split, rtol=0.0, atol=0.0)
    with pytest.raises(ValueError, match="threads"):
        BatchedHighwayEnv(batch_size=2, threads=0)


def test_auto_is_cpp_on_cpu_and_torch_elsewhere():
    assert BatchedHighwayEnv(batch_size=2, seed=0).kernel == "cpp"
    assert _resolve_kernel("auto", torch.device("meta")) == "torch"
    assert _resolve_kernel("torch", torch.device("cpu")) == "torch"
    with pytest.raises(ValueError, match="kernel must be one of"):
        BatchedHighwayEnv(batch_size=2, kernel="numba")


@pytest.mark.parametrize("device", ["meta", "cuda"])
def test_cpp_kernel_refuses_a_non_cpu_device(device):
    with pytest.raises(ValueError, match="CPU tensors only"):
        BatchedHighwayEnv(batch_size=2, device=device, kernel="cpp")
    scenes = sim.spawn_scenes(2, lanes_count=LANES, vehicles_count=2, vehicles_density=1.0, ego_spacing=2.0,
                              generator=None, dtype=torch.float64).to("meta")
    with pytest.raises(ValueError, match="CPU tensors only"):
        frame_kernel.simulate_cpp(scenes, scenes.ego_acceleration, scenes.ego_steering, frames=1, dt=DT,
                                  lanes_count=LANES, adversarial=False)


def _lanes_available() -> list[int]:
    flags = frame_kernel.cpu_flags()
    return [lanes for lanes, needed in frame_kernel.SIMD_CPU_FLAGS.items() if needed <= flags]


@pytest.fixture
def fresh_kernel_cache():
    frame_kernel.load_kernel.cache_clear()
    yield
    frame_kernel.load_kernel.cache_clear()


@pytest.mark.slow
@pytest.mark.parametrize("lanes", _lanes_available() or [pytest.param(8, marks=pytest.mark.skip("no AVX2/AVX-512"))])
@pytest.mark.parametrize("adversarial", [False, True])
def test_every_simd_width_matches_the_scalar_path_and_torch(lanes, adversarial, monkeypatch, fresh_kernel_cache):
    """AVX-512 (8 scenes per vector) and AVX2 (4) where the CPU has them, with a batch that
    leaves a partial block; the discrete fields agree exactly, the floats to a few ulps."""
    monkeypatch.setattr(frame_kernel, "cpu_flags", lambda: frozenset(frame_kernel.SIMD_CPU_FLAGS[lanes]))
    assert frame_kernel.load_kernel().highway_simd_lanes() == lanes
    generator = torch.Generator().manual_seed(lanes + adversarial)
    scenes = sim.spawn_scenes(37, lanes_count=LANES, vehicles_count=20, vehicles_density=1.0, ego_spacing=2.0,
                              generator=generator, dtype=torch.float64)
    for _ in range(6):
        steering = (torch.rand(37, generator=generator, dtype=torch.float64) * 2 - 1) * 0.1
        acceleration = torch.rand(37, generator=generator, dtype=torch.float64) * 10 - 5
        kwargs = dict(frames=FRAMES, dt=DT, lanes_count=LANES, adversarial=adversarial,
                      noise_draws=_noise(generator, FRAMES, scenes) if adversarial else None)
        reference, ours = _both(scenes, acceleration, steering, **kwargs)
        _compare(reference, ours, rtol=1e-12, atol=1e-12)
        scalar = frame_kernel.simulate_cpp(scenes, acceleration, steering, simd=False, **kwargs)
        _compare(scalar, ours, rtol=1e-12, atol=1e-12)
        scenes = reference


def test_simd_width_follows_the_cpu_flags_and_the_switch(monkeypatch):
    x86 = platform.machine() in ("x86_64", "AMD64")
    assert frame_kernel.simd_lanes(frozenset({"avx2", "avx512f", "avx512dq"})) == (8 if x86 else 1)
    assert frame_kernel.simd_lanes(frozenset({"avx2", "avx512f"})) == (4 if x86 else 1)
    assert frame_kernel.simd_lanes(frozenset({"sse4_2"})) == 1
    monkeypatch.setenv(frame_kernel.SIMD_ENV, "0")
    assert frame_kernel.simd_lanes(frozenset({"avx2", "avx512f", "avx512dq"})) == 1
    monkeypatch.setenv(frame_kernel.SIMD_ENV, "yes")
    with pytest.raises(ValueError, match="'yes'"):
        frame_kernel.simd_lanes(frozenset())
    paths = {frame_kernel.kernel_library_path(lanes)[0] for lanes in (1, 4, 8)}
    assert len(paths) == 3  # the width is in the cache key
    with pytest.raises(ValueError, match="got 16"):
        frame_kernel.build_flags(16)


@pytest.mark.slow
def test_a_failing_simd_build_falls_back_to_the_scalar_kernel(monkeypatch, tmp_path, fresh_kernel_cache):
    monkeypatch.setenv("TORCHRL_SRPO_CACHE", str(tmp_path / "cache"))
    monkeypatch.setattr(frame_kernel, "cpu_flags", lambda: frozenset({"avx2"}))
    monkeypatch.setattr(frame_kernel, "SIMD_LINK_FLAGS", ("-lno-such-vector-libm",))
    with pytest.warns(UserWarning, match="SIMD frame kernel does not build here"):
        kernel = frame_kernel.load_kernel()
    assert kernel.highway_simd_lanes() == 1


@pytest.mark.slow
def test_a_cpu_without_simd_gets_the_scalar_kernel(monkeypatch, fresh_kernel_cache):
    monkeypatch.setattr(frame_kernel, "cpu_flags", lambda: frozenset({"sse2"}))
    assert frame_kernel.load_kernel().highway_simd_lanes() == 1
    generator = torch.Generator().manual_seed(11)
    scenes = sim.spawn_scenes(9, lanes_count=LANES, vehicles_count=8, vehicles_density=1.0, ego_spacing=2.0,
                              generator=generator, dtype=torch.float64)
    zero = torch.zeros(9, dtype=torch.float64)
    kwargs = dict(frames=FRAMES, dt=DT, lanes_count=LANES, adversarial=False)
    scalar_only = frame_kernel.simulate_cpp(scenes, zero, zero, **kwargs)  # simd=True, but there is none
    _compare(sim.simulate(scenes, zero, zero, **kwargs), scalar_only, rtol=1e-12, atol=1e-12)
    frame_kernel.load_kernel.cache_clear()
    monkeypatch.undo()
    _compare(frame_kernel.simulate_cpp(scenes, zero, zero, simd=False, **kwargs), scalar_only, rtol=0.0, atol=0.0)


@pytest.fixture
def no_compiler(monkeypatch, tmp_path):
    monkeypatch.setenv("CXX", str(tmp_path / "no-such-g++"))
    monkeypatch.setenv("TORCHRL_SRPO_CACHE", str(tmp_path / "cache"))
    frame_kernel.load_kernel.cache_clear()
    yield
    frame_kernel.load_kernel.cache_clear()


def test_missing_compiler_refuses_cpp_and_auto_falls_back_with_a_warning(no_compiler):
    with pytest.raises(RuntimeError, match="no C\\+\\+ compiler found"):
        BatchedHighwayEnv(batch_size=2, kernel="cpp")
    with pytest.warns(UserWarning, match="C\\+\\+ frame kernel unavailable .*no C\\+\\+ compiler.*using the torch kernel"):
        env = BatchedHighwayEnv(batch_size=2, seed=0)
    assert env.kernel == "torch"
    env.rollout(2, break_when_any_done=False)


@pytest.mark.slow
def test_concurrent_builds_are_atomic(tmp_path):
    """Several processes building into an empty cache at once all load a whole library."""
    cache = tmp_path / "cache"
    code = (
        "from torchrl_srpo.envs.highway import frame_kernel as k; "
        "lib = k.load_kernel(); print(lib.highway_kernel_abi_version())"
    )
    environment = {**os.environ, "TORCHRL_SRPO_CACHE": str(cache)}
    processes = [subprocess.Popen([sys.executable, "-c", code], env=environment, stdout=subprocess.PIPE,
                                  stderr=subprocess.PIPE, text=True) for _ in range(3)]
    results = [process.communicate(timeout=600) for process in processes]
    for process, (out, err) in zip(processes, results):
        assert process.returncode == 0, err
        assert out.strip() == str(frame_kernel.ABI_VERSION)
    assert len(list(cache.glob("*.so"))) == 1 and not list(cache.glob(".build-*"))


def test_generated_header_carries_the_python_constants():
    header = frame_kernel.constants_header()
    for name in ("VEHICLE_LENGTH", "LANE_WIDTH", "KP_LATERAL", "_TWO_SQRT_AB", "POLITENESS"):
        value = float(getattr(sim, name))
        assert f"constexpr double {name} = {value.hex()};" in header
    assert f"constexpr double PI = {math.pi.hex()};" in header
    for index, name in enumerate(frame_kernel.KERNEL_FIELDS):
        assert f"FIELD_{name.upper()} = {index}," in header


def test_the_cache_check_catches_truncated_corrupted_and_unrecorded_libraries(tmp_path):
    library = tmp_path / "highway_frame_kernel_x.so"
    library.write_bytes(bytes(range(256)) * 40)
    assert not frame_kernel.cached_library_intact(library)  # no sidecar: never trusted
    frame_kernel._write_atomically(frame_kernel._sidecar(library), frame_kernel._digest_file(library))
    assert frame_kernel.cached_library_intact(library)
    original = library.read_bytes()
    library.write_bytes(original[: len(original) // 2])
    assert not frame_kernel.cached_library_intact(library)
    library.write_bytes(original[:100] + b"\xff" + original[101:])  # same size, one byte changed
    assert not frame_kernel.cached_library_intact(library)
    library.write_bytes(original)
    assert frame_kernel.cached_library_intact(library)
    library.unlink()
    assert not frame_kernel.cached_library_intact(library)


def test_a_damaged_library_whose_rebuild_fails_falls_back_with_one_warning(monkeypatch, tmp_path, fresh_kernel_cache):
    monkeypatch.setenv("TORCHRL_SRPO_CACHE", str(tmp_path / "cache"))
    monkeypatch.setattr(frame_kernel, "cpu_flags", lambda: frozenset({"sse2"}))
    library = frame_kernel.kernel_library_path()[0]
    library.parent.mkdir(parents=True)
    library.write_bytes(b"not a shared object")

    def failing_build(*args):
        raise frame_kernel.KernelUnavailable("compiler exploded")

    monkeypatch.setattr(frame_kernel, "_build", failing_build)
    with pytest.warns(UserWarning) as caught:
        env = BatchedHighwayEnv(batch_size=2, seed=0)
    assert env.kernel == "torch"
    assert len(caught) == 1 and "compiler exploded" in str(caught[0].message)


_LOAD_IN_A_FRESH_PROCESS = (
    "from torchrl_srpo.envs.highway.batched import BatchedHighwayEnv; "
    "import warnings; warnings.simplefilter('error'); "
    "print(BatchedHighwayEnv(batch_size=2, seed=0).kernel)"
)


@pytest.mark.slow
@pytest.mark.parametrize("damage", ["truncate", "same_size_garbage", "short_garbage", "no_sidecar"])
def test_a_damaged_cached_library_is_rebuilt_not_loaded(damage, tmp_path):
    """A truncated shared object aborts the process in dlopen (SIGBUS); the cache never opens one."""
    environment = {**os.environ, "TORCHRL_SRPO_CACHE": str(tmp_path / "cache"), frame_kernel.SIMD_ENV: "0"}

    def fresh_process() -> subprocess.CompletedProcess:
        return subprocess.run([sys.executable, "-c", _LOAD_IN_A_FRESH_PROCESS], env=environment,
                              capture_output=True, text=True, timeout=600)

    first = fresh_process()
    assert first.returncode == 0 and first.stdout.strip() == "cpp", first.stderr
    (library,) = (tmp_path / "cache").glob("*.so")
    built = library.read_bytes()
    if damage == "truncate":
        with open(library, "r+b") as handle:
            handle.truncate(len(built) // 3)
    elif damage == "same_size_garbage":
        library.write_bytes(bytes(len(built)))
    elif damage == "short_garbage":
        library.write_bytes(b"garbage\n")
    else:
        frame_kernel._sidecar(library).unlink()
    second = fresh_process()
    assert second.returncode == 0, second.stderr[-2000:]
    assert second.stdout.strip() == "cpp", second.stderr  # rebuilt, no fallback warning
    assert library.read_bytes() == built and frame_kernel.cached_library_intact(library)
    assert not list((tmp_path / "cache").glob(".build-*"))
