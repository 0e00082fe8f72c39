# Embedded default: ViT-tiny/16 at 112 px (7x7 patches) with a light 256-d x 2 decoder, so that
# ~10 minutes on 2 CPU cores see enough frames. Export meta records img_size=112.
arch: vit_tiny
img_size: 112
decoder_embed_dim: 256
decoder_depth: 2
decoder_num_heads: 8
mask_ratio: 0.75
norm_pix_loss: true
embed_dim: null
depth: null
num_heads: null
