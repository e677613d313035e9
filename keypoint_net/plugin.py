"""keypoint_net as a jaxvs plugin (:mod:`jaxvs.plugins`): its commands, the image detector of
``jaxvs serve`` and the rendered-scene detectors of ``jaxvs evaluate --detector network``."""

from __future__ import annotations

from jaxvs import plugins


def _add_commands(sub) -> None:
    from keypoint_net import cli

    cli.add_commands(sub)


def _image_detector(object_name: str, weights=None, mesh=None):
    import keypoint_net

    if mesh is None:
        return keypoint_net.load_detector(object_name, weights=weights)
    return keypoint_net.load_detector(object_name, weights=weights, mesh=mesh)


def _scene_detectors(parts, **options):
    from keypoint_net import closed_loop

    return closed_loop.detectors(parts, **options)


def _close() -> None:
    from keypoint_net import closed_loop

    closed_loop.close_pools()


def plugin() -> plugins.Plugin:
    """The plugin (the ``jaxvs.plugins`` entry point of this distribution)."""
    from keypoint_net.weights import WeightsNotFoundError

    return plugins.Plugin(
        name="keypoint_net",
        add_commands=_add_commands,
        image_detector=_image_detector,
        scene_detectors=_scene_detectors,
        close=_close,
        errors=(WeightsNotFoundError,),
    )
