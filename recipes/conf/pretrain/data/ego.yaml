# @package _global_
# The paper's "Ego" mixture (Radosavovic et al. 2022, Sec. 4): Ego4D frames at 0.2 fps, Epic Kitchens
# at 1 fps, Something-Something at 0.3 fps, plus the ImageNet and 100 Days of Hands image folders
# (paper: 2.6M + 1.2M + 0.7M HoI = 4.5M images). Videos are extracted once, resumably, into
# data.frames_dir (default: the user cache); per-source frame counts are printed before training.
#   python -m recipes.pretrain model=vit_base data=ego data.base=/datasets
# The paper's schedule for this data (mvp_tr.mae.config.PAPER_SCHEDULES, read through the mae_paper resolver): 400 epochs, MAE's base lr 1.5e-4
# and 40 warm-up epochs, weight decay 0.05, at the batch that fits: the paper's effective batch is 4096;
# a smaller one keeps blr and scales the peak lr linearly (lr = blr x batch_size x accum_iter x processes / 256,
# MAE's rule). batch_size=64 accum_iter=64 (or 8 GPUs x 64 x 8) is the paper's 4096 exactly.
epochs: ${mae_paper:ego.epochs}
warmup_epochs: ${mae_paper:ego.warmup_epochs}
blr: ${mae_paper:ego.blr}
weight_decay: ${mae_paper:ego.weight_decay}
data:
  base: ???
  num_workers: 8
  sources:
    ego4d: {kind: video, root: "${data.base}/ego4d", fps: 0.2}
    epic_kitchens: {kind: video, root: "${data.base}/epic_kitchens", fps: 1.0}
    something_something: {kind: video, root: "${data.base}/something_something", fps: 0.3}
    imagenet: {kind: images, root: "${data.base}/imagenet/train"}
    100doh: {kind: images, root: "${data.base}/100doh"}
