# MAE recipe decoder (512-d, 8 blocks, 16 heads); the encoder is encoders.mae.build_vit("vit_large_256").
arch: vit_large_256
img_size: 256
decoder_embed_dim: 512
decoder_depth: 8
decoder_num_heads: 16
mask_ratio: 0.75
norm_pix_loss: true
embed_dim: null
depth: null
num_heads: null
