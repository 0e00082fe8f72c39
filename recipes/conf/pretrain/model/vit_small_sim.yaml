# ViT-S/16 at 112 px with the sim default's light 256-d x 2 decoder: the larger model of the
# laptop scale grid (python -m recipes.scale preset=laptop). Export meta records img_size=112.
arch: vit_small
# the project's own MAE's input size and decoder (mvp_tr.mae.config.mae_sim_model_config, stated there)
img_size: ${mae_sim:model.img_size}
decoder_embed_dim: ${mae_sim:model.decoder_embed_dim}
decoder_depth: ${mae_sim:model.decoder_depth}
decoder_num_heads: ${mae_sim:model.decoder_num_heads}
