"""Rendering on a Ray cluster (the ``ray`` extra): :mod:`.cluster` starts or joins a cluster
and runs a pool of worker actors that each load a scene once; :mod:`.frames` renders the
frames of an animation on them. Ray is imported only when a cluster is used."""
