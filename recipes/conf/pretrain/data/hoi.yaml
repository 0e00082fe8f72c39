# @package _global_
# The paper's "HoI" mixture (Xiao et al. 2022, MVP): ~700k frames of hand-object interaction from
# Epic Kitchens (1 fps), Something-Something (0.3 fps) and the 100 Days of Hands images. Videos are
# extracted once, resumably, into data.frames_dir (default: the user cache).
#   python -m recipes.pretrain model=vit_small data=hoi data.base=/datasets
#   python -m recipes.scale 'model=[vits,vitb]' 'data=[hoi]' pretrain=true data_base=/datasets
# The paper's schedule for this data (mvp_tr.mae.config.PAPER_SCHEDULES, read through the mae_paper resolver): 1600 epochs, MAE's base lr 1.5e-4
# and 40 warm-up epochs, weight decay 0.05, at the batch that fits: the paper's effective batch is 4096;
# a smaller one keeps blr and scales the peak lr linearly (lr = blr x batch_size x accum_iter x processes / 256,
# MAE's rule). batch_size=64 accum_iter=64 (or 8 GPUs x 64 x 8) is the paper's 4096 exactly.
epochs: ${mae_paper:hoi.epochs}
warmup_epochs: ${mae_paper:hoi.warmup_epochs}
blr: ${mae_paper:hoi.blr}
weight_decay: ${mae_paper:hoi.weight_decay}
data:
  base: ???
  num_workers: 8
  sources:
    epic_kitchens: {kind: video, root: "${data.base}/epic_kitchens", fps: 1.0}
    something_something: {kind: video, root: "${data.base}/something_something", fps: 0.3}
    100doh: {kind: images, root: "${data.base}/100doh"}
