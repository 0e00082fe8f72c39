# Embedded default: frames rendered from the project's simulated scenes (mvp_tr.mae.sim_frames),
# cached under the user cache. Setting data.root=<folder> trains on that image folder instead.
root: null
sources: null
sim_frames: 12000
sim_size: 112
sim_seed: 0
num_workers: 1
