"""One finished scene's artifacts as the report needs them, each read once
(nvsgrasp.report.visuals.SceneArtifacts): the reduce task and ``nvsgrasp show`` build on it."""

from __future__ import annotations

from collections.abc import Mapping, Sequence

import numpy as np

from nvsgrasp.report.visuals import SceneArtifacts, shown_view_ids
from storage import codecs
from storage.store import ArtifactRef, ArtifactStore


def read_scene_artifacts(store: ArtifactStore, scene: str, refs: Mapping[str, ArtifactRef],
                         branches: Sequence[str], objects: bool = True) -> SceneArtifacts:
    """Read ``views``, ``render`` (arrays and metrics), ``post-<b>`` and ``eval-<b>`` of each branch
    in ``branches`` that ``refs`` has, the shown views' dataset images and (``objects``) the scene's
    objects from ``load``.

    The dataset images come from the render artifact, which stores those the report shows; an older
    render artifact without them has them read from the dataset, and when that fails too the bundle
    has none and says why in ``problem``.
    """
    from nvsgrasp.data.graspnet import DatasetError

    views = codecs.read_views(store, refs["views"])
    render = codecs.read_render(store, refs["render"])
    loaded = codecs.read_loaded_scene(store, refs["load"]) if objects or "K" not in render else None
    ids = shown_view_ids(views)
    images, problem = codecs.shown_images(render, ids), ""
    if images is None:
        try:
            sc = loaded if loaded is not None else codecs.read_loaded_scene(store, refs["load"])
            images = np.stack([sc.rgb(v) for v in ids]), np.stack([sc.depth(v) for v in ids])
        except (DatasetError, OSError) as exc:
            problem = str(exc)
    shown = {} if images is None else {v: (images[0][i], images[1][i]) for i, v in enumerate(ids)}
    # Intrinsics of the render's images (splat.image_scale); an older render artifact without K is full size.
    K = render["K"] if "K" in render else loaded.K  # noqa: SIM401 (loaded is None when render has K and objects=False)
    have = [b for b in branches if f"post-{b}" in refs and f"eval-{b}" in refs]
    return SceneArtifacts(
        scene=scene, views=views, render=render, K=K, metrics=codecs.read_metrics(store, refs["render"]),
        evals={b: codecs.read_eval(store, refs[f"eval-{b}"]) for b in have},
        grasps={b: codecs.read_grasps(store, refs[f"post-{b}"]) for b in have},
        images=shown, objects=loaded.objects if objects and loaded is not None else None,
        dataset_root=str(loaded.root) if loaded is not None else "", problem=problem)
