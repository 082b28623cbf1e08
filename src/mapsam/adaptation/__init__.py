"""Adaptation: the network fine-tuned on the pipeline's own labels, without GT.

``sequence`` adapts each scene (by default on its own, from the source model; ``--mode
sequential`` carries the network from scene to scene) and scores it (``mapsam adapt``),
``labelling`` finds or makes each scene's training labels, ``label_quality`` weighs their
pixels, ``replay`` builds the replay pool and its mixing, ``weight_merge`` keeps a network part
of the way, ``scores`` scores networks and labels and sums a run up, ``layout`` names the run
folder's files, ``online`` is the streaming loop (``OnlineLoop``, ``mapsam online``),
``config`` the settings. Import from the submodules: this package stays light.
"""
