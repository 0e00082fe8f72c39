# The paper's "HoI" mixture (Xiao et al. 2022, MVP): ~700k frames of hand-object interaction from
# Epic Kitchens (1 fps), Something-Something (0.3 fps) and the 100 Days of Hands images. Videos are
# extracted once, resumably, into data.frames_dir (default: the user cache).
#   python -m recipes.pretrain model=vit_small data=hoi data.base=/datasets
#   python -m recipes.scale 'model=[vits,vitb]' 'data=[hoi]' pretrain=true data_base=/datasets
base: ???
root: null
frames_dir: null
num_workers: 8
sources:
  epic_kitchens: {kind: video, root: "${data.base}/epic_kitchens", fps: 1.0}
  something_something: {kind: video, root: "${data.base}/something_something", fps: 0.3}
  100doh: {kind: images, root: "${data.base}/100doh"}
