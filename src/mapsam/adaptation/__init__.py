"""Adaptation: the network fine-tuned on the pipeline's own labels, without GT.

``sequence`` adapts scene after scene with replay and scores forgetting (``mapsam adapt``),
``replay`` builds the replay pool and the 1:1 mixing, ``online`` is the streaming loop
(``OnlineLoop``, ``mapsam online``), ``config`` the settings. Import from the submodules: this
package stays light.
"""
