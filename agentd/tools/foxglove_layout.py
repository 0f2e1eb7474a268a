"""A Foxglove layout for the derived channels of :mod:`agentd.tools.foxglove_scene`.

Built with the SDK's typed layout classes (``foxglove.layouts``): a 3D panel on the
``world`` frame with the scene, the poses and the transforms; plots of the formation
error, the closest pair against D and the clearance to the posts; the agents' tick work,
solve times, slack and modes; the log. ``deploy/foxglove/fleet.json`` is :func:`fleet_layout` with
no agent (the fleet's panels only); `agentd export` writes one for the mission's
agents beside its output (``OUT.layout.json``). Import it in Foxglove with Layouts ->
Import from file.
"""

from __future__ import annotations

from collections.abc import Sequence

from agentd.tools.foxglove_scene import agent_metrics_topic

__all__ = ["fleet_layout"]

_COLOURS = ("#4e79a7", "#f28e2b", "#e15759", "#76b7b2", "#59a14f", "#edc948", "#b07aa1", "#ff9da7", "#9c755f", "#bab0ac")


def fleet_layout(agent_ids: Sequence[str] = ()) -> str:
    """The layout as JSON text; per-agent series for ``agent_ids`` (at most the first 10 drawn)."""
    import foxglove.layouts as L

    shown = list(agent_ids)[:10]
    scene = L.ThreeDeePanel(title="fleet (ENU world frame)", config=L.ThreeDeeConfig(
        follow_tf="world", fixed_frame="world",
        camera_state=L.ThreeDeeCameraState(distance=25.0, perspective=True, phi=50.0, target=(0.0, 0.0, 0.0), theta_offset=0.0),
        topics={"/scene": L.BaseRendererSceneUpdateTopicSettings(visible=True),
                "/scene/static": L.BaseRendererSceneUpdateTopicSettings(visible=True),
                "/poses": L.BaseRendererPosesTopicSettings(visible=False)}))
    err = L.PlotPanel(title="formation error (m)", config=L.PlotConfig(show_legend=True, paths=[
        L.PlotSeries(value="/fleet/metrics.formation_error_m", label="formation error", color=_COLOURS[0])]))
    clear = L.PlotPanel(title="closest pair and post (m) against D", config=L.PlotConfig(show_legend=True, min_y_value=0.0, paths=[
        L.PlotSeries(value="/fleet/metrics.closest_pair_m", label="closest pair", color=_COLOURS[1]),
        L.PlotSeries(value="/fleet/metrics.closest_post_m", label="closest post surface", color=_COLOURS[4]),
        L.PlotSeries(value="/fleet/metrics.D_m", label="D", color=_COLOURS[2], line_style="dashed")]))
    solve = L.PlotPanel(title="solve time (ms)", config=L.PlotConfig(show_legend=True, paths=[
        L.PlotSeries(value=f"{agent_metrics_topic(i)}.solve_time_ms", label=i, color=_COLOURS[k % len(_COLOURS)]) for k, i in enumerate(shown)]))
    work = L.PlotPanel(title="tick work (ms)", config=L.PlotConfig(show_legend=True, paths=[
        L.PlotSeries(value=f"{agent_metrics_topic(i)}.tick_work_ms", label=i, color=_COLOURS[k % len(_COLOURS)]) for k, i in enumerate(shown)]))
    slack = L.PlotPanel(title="slack", config=L.PlotConfig(show_legend=True, paths=[
        L.PlotSeries(value=f"{agent_metrics_topic(i)}.slack", label=i, color=_COLOURS[k % len(_COLOURS)]) for k, i in enumerate(shown)]))
    modes = L.StateTransitionsPanel(title="modes", config=L.StateTransitionsConfig(paths=[
        L.StateTransitionsSeries(value=f"{agent_metrics_topic(i)}.mode", label=i) for i in shown]))
    log = L.LogPanel(title="events", config=L.LogConfig(topic_to_render="/log", show_level=True, show_time=True))
    plots = [L.SplitItem(content=err), L.SplitItem(content=clear)]
    if shown:
        plots.append(L.SplitItem(content=L.TabContainer(tabs=[L.TabItem(title="tick work", content=work),
                                                              L.TabItem(title="solve time", content=solve),
                                                              L.TabItem(title="slack", content=slack),
                                                              L.TabItem(title="modes", content=modes)])))
    right = L.SplitContainer(direction="column", items=[*plots, L.SplitItem(content=log)])
    layout = L.Layout(content=L.SplitContainer(direction="row", items=[L.SplitItem(proportion=1.4, content=scene),
                                                                     L.SplitItem(proportion=1.0, content=right)]))
    return layout.to_json()
