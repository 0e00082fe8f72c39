# MAE recipe decoder (512-d, 8 blocks, 16 heads); the encoder is encoders.mae.build_vit("vit_large_256").
arch: vit_large_256
img_size: 256
