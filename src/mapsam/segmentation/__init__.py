"""DeepLabV3 semantic segmentation, the network the loop adapts.

``model`` builds it, ``checkpoint`` saves and loads it (mapsam, torchvision and Lightning
files), ``inference`` runs it in batches (``Labeler``), ``dataset`` serves labelled frames with
augmentation, ``train`` holds the training loop (``fit``) and source training, ``config`` the
settings, ``bench`` the speed benchmark. Import from the submodules: this package stays light.
"""
