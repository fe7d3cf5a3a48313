"""Training: stage 1 (DeepSDF auto-decoder), latent reconstruction, stage 2 (image encoder).

- :mod:`corepp.train.config`      dataclass configs and the named schedules (paper, cpu, smoke)
- :mod:`corepp.train.checkpoint`  resumable checkpoints (torch state dicts loaded with ``weights_only=True``)
- :mod:`corepp.train.loop`        the epoch loop both stages share (resume, validation cadence, best epoch)
- :mod:`corepp.train.decoder`     stage 1: decoder + one latent per shape
- :mod:`corepp.train.reconstruct` latent optimisation with the decoder frozen, on complete shapes (the encoder's
  targets, the decoder's validation); the fit to a partial cloud is inference: :mod:`corepp.cloud_fit`
- :mod:`corepp.train.encoder`     stage 2: CoRe++ / CoRe encoder onto the decoder's latents
"""
