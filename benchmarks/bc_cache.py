"""One BC epoch on cached features vs the same epoch re-encoding pixels through the same frozen ViT.

    python -m benchmarks.bc_cache [--demos 10] [--encoder mae_vit_small] [--repeats 3]

Both sides train the same controller with the same trainer (``mvp_tr.bc.train.train_bc``) on the same
frames of real ReachBlock demos; the only difference is where the feature comes from. Target:
cached >= 100x faster. The one-off cost of building the cache is printed too.
"""

from __future__ import annotations

import argparse
import os
import statistics
import tempfile
import time

os.environ.setdefault("MUJOCO_GL", "egl")
os.environ.setdefault("HF_HUB_OFFLINE", "1")


def _timed(fn, repeats: int) -> float:
    times = []
    for _ in range(repeats):
        t0 = time.perf_counter()
        fn()
        times.append(time.perf_counter() - t0)
    return statistics.median(times)


def main(argv=None) -> float:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--demos", type=int, default=10)
    p.add_argument("--encoder", default="mae_vit_small")
    p.add_argument("--batch-size", type=int, default=128)
    p.add_argument("--repeats", type=int, default=3)
    args = p.parse_args(argv)

    import torch

    from encoders import create_encoder
    from mvp_tr.core import keys
    from mvp_tr.config import BCConfig
    from mvp_tr.bc.train import train_bc
    from mvp_tr.data import cached_features, collect_task_demos
    from mvp_tr.config import ControllerConfig
    from mvp_tr.policy import make_policy

    tmp = tempfile.mkdtemp(prefix="bc_cache_bench_")
    ds = collect_task_demos("reach_block", args.demos, data_root=tmp, progress=False)
    enc = create_encoder(args.encoder, weights="random")
    t0 = time.perf_counter()
    feats = cached_features(ds, enc, cache_root=os.path.join(tmp, "features"), progress=False)
    build_s = time.perf_counter() - t0
    t0 = time.perf_counter()
    cached_features(ds, enc, cache_root=os.path.join(tmp, "features"), progress=False)
    reuse_s = time.perf_counter() - t0

    cfg = ControllerConfig(feature_dim=enc.embed_dim)
    bc = BCConfig(epochs=1, batch_size=args.batch_size, warmup_epochs=0)
    pixels = ds.frames(keys=[keys.image_key("wrist"), keys.STATE, keys.ACTION])
    torch.manual_seed(0)
    on_cache = make_policy(cfg)
    re_encode = make_policy(cfg, encoder=enc)
    cached_s = _timed(lambda: train_bc(on_cache, feats, bc, progress=False), args.repeats)
    pixel_s = _timed(lambda: train_bc(re_encode, pixels, bc, progress=False), max(1, args.repeats - 1))
    ratio = pixel_s / cached_s

    n = ds.num_frames
    print(f"BC epoch, {n} frames of {len(ds)} ReachBlock demos, encoder {enc.name} "
          f"({enc.weights_description}), batch {args.batch_size}, torch threads {torch.get_num_threads()}")
    print(f"{'path':<34}{'seconds':>10}{'frames/s':>12}")
    print(f"{'epoch re-encoding pixels':<34}{pixel_s:>10.3f}{n / pixel_s:>12.0f}")
    print(f"{'epoch on cached features':<34}{cached_s:>10.4f}{n / cached_s:>12.0f}")
    print(f"{'(one-off) build feature cache':<34}{build_s:>10.3f}{n / build_s:>12.0f}")
    print(f"{'(reuse) open feature cache':<34}{reuse_s:>10.4f}{'':>12}")
    print(f"ratio cached / re-encode speed-up: {ratio:.0f}x (target >= 100x)")
    return ratio


if __name__ == "__main__":
    main()
