"""AutoAvatar (Bai et al., ECCV 2022), small and faithful: a map of the package.

The paper's method, in the order of one autoregressive step (read in this order):

    observer.py    Sec. 3.1   articulated observer points: the signed heights H_t of an SDF
                              along the posed template's normals (the state)
    targets.py     Sec. 3.4   the signed heights measured on every raw scan (training targets)
    encoding.py    Sec. 3.2   Eq. (1) pose and height derivatives, g(x), Eq. (2) pose
                              localization; `DynamicFeatureEncoder` (inputs -> Z_{t+1})
    uv.py          Sec. 3.2   per-vertex channels splatted into the UV map and read back
    unet.py        Sec. 3.2   the UNet that turns the UV map into the feature map Z_uv
    decoder.py     Sec. 3.3   the articulation-aware decoder: k nearest vertices, rotation-
                              invariant local coordinates, weighted pooling, the SDF MLP
    model.py       Sec. 3     `AutoAvatar`: encoder + decoder, one step H_{t-T+1..t} -> f_{t+1}
    losses.py      Eq. (3)    the IGR losses L_s, L_n, L_igr, L_o and their point sets, and
                              the tutorial's heights objectives L_hp, L_hs beside them
    train.py       Sec. 3.4   staged training: teacher forcing, then rollout; the configs
    rollout.py     Sec. 3.4   inference: the autoregressive rollout, frozen parts
    meshing.py     Sec. 4     marching cubes of a predicted SDF, coarse to fine
    metrics.py     Sec. 4.1   scan-to-prediction distance and its rollout protocol
    evaluate.py    Table 1    every predictor beside Template and Hold on the same rollouts

The other rows of Table 1, each a configuration of the shared parts or a model of its own:

    posetcn.py     Sec. 4.1   PoseTCN: a temporal convolution over 16 localized poses
    embeddings.py  Sec. 4.1   G-embed and L-embed: autoregression of learned latent codes
    snarf.py       Sec. 4.1   SNARF: a canonical surface posed by a forward skinning field,
                              canonical correspondences by Broyden's method
    softsmpl.py    Fig. 7     SoftSMPL: a GRU over the fitted poses predicting the template's
                              soft-tissue offsets, trained on registrations

Around it: ``pretrained.py`` (the shipped models: export, load, check), ``cli.py`` (the
command line, ``python -m minimal_autoavatar``), ``viz.py`` (figures that render headless),
``settings.py`` (the run-time settings: fast mode) and ``course/`` (exercises, learner
editions, grading; the method never imports it). Where the tutorial departs from the paper,
and what each departure measurably buys: benchmarks/RESULTS.md.
"""
