"""mvp_tr: real-world robot learning with masked visual pre-training, torchrl-native.

Kept deliberately light: importing ``mvp_tr`` (or the base modules ``mvp_tr.core.keys`` and
``mvp_tr.core.checkpoint``) pulls in nothing else of ours, so every layer may use the base.
"""

__version__ = "0.1.0"
