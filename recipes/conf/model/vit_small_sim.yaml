# ViT-S/16 at 112 px with the embedded default's light 256-d x 2 decoder: the larger model of the
# embedded scale grid (python -m recipes.scale preset=embedded). Export meta records img_size=112.
arch: vit_small
img_size: 112
decoder_embed_dim: 256
decoder_depth: 2
decoder_num_heads: 8
mask_ratio: 0.75
norm_pix_loss: true
embed_dim: null
depth: null
num_heads: null
