# MAE recipe decoder (512-d, 8 blocks, 16 heads); the encoder is encoders.mae.build_vit("vit_base").
arch: vit_base
img_size: 224
