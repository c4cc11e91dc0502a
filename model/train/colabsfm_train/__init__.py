"""Training side of colabsfm's registration network (RefineRoITr, after the ColabSfM paper).

Modules, named after what they model:

* ``prepare``        robust σ/√2 normalisation, subsampling, PCA normals (mirrors
                     ``model/src/prepare.rs`` and ``model/src/normals.rs``; the Rust side is the
                     reference).
* ``neighbourhoods`` the integer inputs of the network: point kNN, superpoints (FPS),
                     superpoint kNN, patches, upsampling neighbours (see ``CONTRACT.md``).
* ``data``           pair loader over ``colabsfm dataset`` output, augmentation, ground-truth
                     correspondences, train/validation split by scene.
* ``network``        PPF encoding, encoder, global transformer, decoder, refinement transformer,
                     Sinkhorn with dustbin; three exportable stages.
* ``losses``         overlap-aware circle loss ``L_s`` and Sinkhorn NLL ``L_p``.
* ``registration``   correspondence extraction, weighted RANSAC + Umeyama, IR / FMR / RR.
* ``train`` / ``export`` / ``fixture`` / ``plot``  the commands.
"""
