"""The Foxglove layout shipped with the project, built with the SDK's layout types.

Three columns: the vessels on a map (``foxglove.LocationFix``), the 3D scene in the ``world``
frame (hulls, d_min/2 circles, thrust arrows, references and goals), and two plots: the
smallest distance over d_min, with the 0.98 line, and each vessel's smallest barrier value
min_j h^ij. ``recordings/layouts/foxglove-crossing.json`` is this for vessels 1-4
(``fleet recordings layout`` writes it; a test checks the file is what the code builds), and
it opens any recording or ``fleet up --foxglove`` live view of up to that many vessels.
"""

from __future__ import annotations

from pathlib import Path

SHIPPED = Path(__file__).resolve().parent / "layouts" / "foxglove-crossing.json"
SAFE_RATIO = 0.98


def layout(vessel_ids=(1, 2, 3, 4)) -> str:
    """The layout as Foxglove's JSON (import it in Foxglove: Layouts, Import from file)."""
    import foxglove.layouts as fl

    vessels = sorted(vessel_ids)
    map_panel = fl.MapPanel(
        title="Vessels on the map",
        config=fl.MapConfig(layer="map", zoom_level=18, follow_topic=f"foxglove/vessel/{vessels[0]}/location"),
    )
    scene = fl.ThreeDeePanel(
        title="Scene (world: east-north-up)",
        config=fl.ThreeDeeConfig(follow_tf="world", fixed_frame="world", follow_mode="follow-none"),
    )
    separation = fl.PlotPanel(
        title="Smallest distance / d_min (safe above 0.98)",
        config=fl.PlotConfig(
            paths=[fl.PlotSeries(value="foxglove/separation.min_over_d_min", label="min distance / d_min")],
            min_y_value=0.0,
            show_legend=True,
        ),
    )
    barriers = fl.PlotPanel(
        title="Smallest barrier value per vessel, min_j h^ij",
        config=fl.PlotConfig(
            paths=[fl.PlotSeries(value=f"foxglove/vessel/{v}/barriers.min_h", label=f"vessel {v}") for v in vessels],
            show_legend=True,
        ),
    )
    plots = fl.SplitContainer(
        direction="column", items=[fl.SplitItem(content=separation), fl.SplitItem(content=barriers)]
    )
    content = fl.SplitContainer(
        direction="row",
        items=[fl.SplitItem(content=map_panel), fl.SplitItem(content=scene), fl.SplitItem(content=plots)],
    )
    return fl.Layout(content=content).to_json()
