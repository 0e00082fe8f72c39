# MAE recipe decoder (512-d, 8 blocks, 16 heads); the encoder is encoders.mae.build_vit("vit_tiny").
arch: vit_tiny
img_size: 224
