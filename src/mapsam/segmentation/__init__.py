"""DeepLabV3 semantic segmentation, the network the loop adapts.

``model`` builds it, ``checkpoint`` saves and loads it (mapsam, torchvision and Lightning
files), ``inference`` runs it in batches (``Labeler``), ``onnx_labeler`` runs a user's ONNX
network in its place, ``bn_domains`` keeps batch norm per domain, ``dataset`` serves labelled
frames with augmentation, ``train`` holds the training loop (``fit``), ``source_training`` and
``feature_cache`` train the source model, ``scoring`` scores a network by domain, ``config``
the settings. Import from the submodules: this package stays light.
"""
