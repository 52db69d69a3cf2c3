"""Interactive pieces of the HTML reports, drawn with plotly.

The 3D view (:func:`mesh_viewer_html`) shows one or two side-by-side scenes (e.g. the
generic and the personalised fit) of one item (a scan or a frame) at a time, picked from a
list: the fitted mesh coloured by its distance to the scan, the scan's points coloured by
their distance to the fit (hidden at first; a legend entry toggles them), and landmarks,
given and fitted, joined by their residuals. All colours share one scale with a colour
bar; grey is "no data". The cameras of the scenes move together.

The first item is drawn by plotly's own figure JSON (and kept by the page for switching
back); the other items' arrays travel as base64 ``int16`` (quantised to 1/32767 of each
array's largest magnitude, ~0.005 mm for a head) so that switching items is a
``Plotly.restyle`` call. plotly.js itself is written
once beside the report (:func:`write_plotly_js`) and loaded with a relative ``<script
src>``, so a report works offline and from ``file://``.
"""

from __future__ import annotations

import base64
import dataclasses
import html
import json
from pathlib import Path

import numpy as np

__all__ = [
    "PLOTLY_JS",
    "ViewerItem",
    "ViewerLayer",
    "figure_html",
    "mesh_viewer_html",
    "write_plotly_js",
]

#: File name of plotly.js beside a report.
PLOTLY_JS = "plotly.min.js"

#: Colour scale of distances (mm): matplotlib's YlOrRd, as in the PNG heat maps.
_YLORRD = ["#ffffcc", "#ffeda0", "#fed976", "#feb24c", "#fd8d3c", "#fc4e2a", "#e31a1c",
           "#bd0026", "#800026"]
_NO_DATA = "#b4b4b4"
#: Enlargement of the 3D view over plotly's default fit (the head fills the view at ~2).
_ZOOM = 1.9
#: Distances that are missing (NaN) are drawn at this fraction of the scale below zero,
#: where the colour scale is grey.
_NAN_FRACTION = 0.1

_CONFIG = {"displaylogo": False, "responsive": True,
           "modeBarButtonsToRemove": ["sendDataToCloud"]}


def write_plotly_js(folder: str | Path) -> Path:
    """Write plotly.js (minified, the version bundled with the plotly package) into ``folder``."""
    from plotly.offline import get_plotlyjs

    path = Path(folder) / PLOTLY_JS
    path.write_text(get_plotlyjs(), encoding="utf-8")
    return path


def figure_html(figure, div_id: str, *, height: int | None = None) -> str:
    """A ``<div>`` and ``<script>`` drawing ``figure`` (plotly.js loaded separately)."""
    if height is not None:
        figure.update_layout(height=height)
    return figure.to_html(full_html=False, include_plotlyjs=False, div_id=div_id,
                          config=_CONFIG)


def base_layout(**extra) -> dict:
    """Layout defaults of every report figure: no heavy template, small margins."""
    layout = {"template": "none", "margin": {"l": 60, "r": 20, "t": 40, "b": 50},
              "font": {"family": "system-ui, sans-serif", "size": 12},
              "legend": {"orientation": "h", "y": -0.2}}
    layout.update(extra)
    return layout


@dataclasses.dataclass
class ViewerLayer:
    """What one scene shows of one item.

    Attributes
    ----------
    vertices : (N, 3) float
        Fitted mesh, mm (the same topology for every item of a scene).
    errors : (N,) float
        Per-vertex distance to the scan (mm), NaN where there is no data.
    points : (M, 3) float
        Scan points in the same frame, mm.
    point_errors : (M,) float
        Their distance to the fit (mm), NaN where the fit does not cover them.
    landmarks_fitted, landmarks_given : (L, 3) float or None
        Landmarks on the fit and given on the scan (rows paired; NaN rows are skipped).
    """

    vertices: np.ndarray
    errors: np.ndarray
    points: np.ndarray
    point_errors: np.ndarray
    landmarks_fitted: np.ndarray | None = None
    landmarks_given: np.ndarray | None = None


@dataclasses.dataclass
class ViewerItem:
    """One entry of the item list: a name and one :class:`ViewerLayer` per scene."""

    name: str
    layers: list[ViewerLayer]


def _encode(values: np.ndarray) -> dict:
    """``{"s": scale, "b": base64 int16}``; NaN becomes -32768."""
    v = np.asarray(values, dtype=np.float64).reshape(-1)
    finite = np.isfinite(v)
    top = float(np.abs(v[finite]).max()) if finite.any() else 0.0
    scale = top / 32767.0 if top > 0 else 1.0
    q = np.full(v.shape, -32768, dtype="<i2")
    q[finite] = np.round(v[finite] / scale).astype("<i2")
    return {"s": scale, "b": base64.b64encode(q.tobytes()).decode("ascii")}


def _shown(values: np.ndarray, vmax: float) -> np.ndarray:
    """Distances as drawn: NaN at the grey bottom of the scale, float32."""
    v = np.asarray(values, dtype=np.float64).copy()
    v[~np.isfinite(v)] = -_NAN_FRACTION * vmax
    return v.astype(np.float32)


def _landmark_arrays(layer: ViewerLayer):
    """Fitted points, given points and residual segments (with NaN breaks), all (·, 3)."""
    empty = np.zeros((0, 3))
    fitted = layer.landmarks_fitted
    given = layer.landmarks_given
    if fitted is None:
        return empty, empty, empty, np.zeros(0)
    fitted = np.asarray(fitted, dtype=np.float64)
    if given is None:
        ok = np.isfinite(fitted).all(axis=1)
        return fitted[ok], empty, empty, np.zeros(0)
    given = np.asarray(given, dtype=np.float64)
    ok = np.isfinite(fitted).all(axis=1) & np.isfinite(given).all(axis=1)
    f, g = fitted[ok], given[ok]
    segments = np.stack([f, g, np.full_like(f, np.nan)], axis=1).reshape(-1, 3)
    return f, g, segments, np.linalg.norm(f - g, axis=1)


def _traces(layer: ViewerLayer, faces: np.ndarray, scene: str, vmax: float,
            first: bool) -> list[dict]:
    """The five traces of one scene: mesh, scan points, fitted and given landmarks, residuals."""
    v = np.asarray(layer.vertices, dtype=np.float32)
    p = np.asarray(layer.points, dtype=np.float32)
    fitted, given, segments, residuals = _landmark_arrays(layer)
    index = faces.astype(np.uint16 if faces.max(initial=0) < 65535 else np.uint32)
    show = first  # one legend entry per kind of trace
    mesh = {
        "type": "mesh3d", "scene": scene, "name": "fitted mesh", "legendgroup": "mesh",
        "showlegend": show, "x": v[:, 0], "y": v[:, 1], "z": v[:, 2],
        "i": index[:, 0], "j": index[:, 1], "k": index[:, 2],
        "intensity": _shown(layer.errors, vmax), "coloraxis": "coloraxis",
        "flatshading": False, "hovertemplate": "fit→scan %{intensity:.2f} mm<extra></extra>",
        "lighting": {"ambient": 0.75, "diffuse": 0.45, "specular": 0.05, "roughness": 0.9,
                     "facenormalsepsilon": 0, "vertexnormalsepsilon": 0},
        "lightposition": {"x": 0, "y": 1e4, "z": 1e5},
    }
    # plotly draws the legend symbol of a colour-mapped scatter3d with a bad colour (and
    # warns), so the legend entry of the points is a separate, empty trace (see _legend)
    points = {
        "type": "scatter3d", "mode": "markers", "scene": scene, "name": "scan points",
        "legendgroup": "scan", "showlegend": False, "visible": "legendonly",
        "x": p[:, 0], "y": p[:, 1], "z": p[:, 2],
        "marker": {"size": 1.6, "color": _shown(layer.point_errors, vmax),
                   "coloraxis": "coloraxis"},
        "hovertemplate": "scan→fit %{marker.color:.2f} mm<extra></extra>",
    }
    lm_fit = {
        "type": "scatter3d", "mode": "markers", "scene": scene, "name": "fitted landmarks",
        "legendgroup": "lmfit", "showlegend": show and len(fitted) > 0,
        "x": fitted[:, 0].astype(np.float32), "y": fitted[:, 1].astype(np.float32),
        "z": fitted[:, 2].astype(np.float32),
        "marker": {"size": 3, "color": "#1f77b4"},
        "hovertemplate": "fitted landmark<extra></extra>",
    }
    lm_given = {
        "type": "scatter3d", "mode": "markers", "scene": scene, "name": "given landmarks",
        "legendgroup": "lmgiven", "showlegend": show and len(given) > 0,
        "x": given[:, 0].astype(np.float32), "y": given[:, 1].astype(np.float32),
        "z": given[:, 2].astype(np.float32), "text": [f"{r:.2f}" for r in residuals],
        "marker": {"size": 3, "color": "#2ca02c", "symbol": "diamond"},
        "hovertemplate": "given landmark, residual %{text} mm<extra></extra>",
    }
    lines = {
        "type": "scatter3d", "mode": "lines", "scene": scene, "name": "landmark residuals",
        "legendgroup": "lmgiven", "showlegend": False,
        "x": segments[:, 0].astype(np.float32), "y": segments[:, 1].astype(np.float32),
        "z": segments[:, 2].astype(np.float32),
        "line": {"color": "#2ca02c", "width": 3}, "hoverinfo": "skip",
    }
    return [mesh, points, lm_fit, lm_given, lines]


def _legend_entry() -> dict:
    """An empty trace standing for the scan points in the legend (toggles their group)."""
    return {"type": "scatter3d", "mode": "markers", "scene": "scene", "name": "scan points",
            "legendgroup": "scan", "showlegend": True, "visible": "legendonly",
            "x": [None], "y": [None], "z": [None],
            "marker": {"size": 6, "color": _YLORRD[4]}, "hoverinfo": "skip"}


def _item_payload(item: ViewerItem) -> list[dict]:
    """Per trace, the arrays that change between items (quantised, see module docstring)."""
    out = []
    for layer in item.layers:
        fitted, given, segments, residuals = _landmark_arrays(layer)
        arrays = [
            {"xyz": _encode(layer.vertices), "c": _encode(layer.errors)},
            {"xyz": _encode(layer.points), "c": _encode(layer.point_errors)},
            {"xyz": _encode(fitted)},
            {"xyz": _encode(given), "t": [f"{r:.2f}" for r in residuals]},
            {"xyz": _encode(segments)},
        ]
        out.extend(arrays)
    return out


def mesh_viewer_html(items: list[ViewerItem], faces: list[np.ndarray], *,
                     scene_titles: list[str], div_id: str, vmax_mm: float,
                     label: str = "scan", height: int = 620) -> str:
    """The 3D view: a picker over ``items`` and one scene per entry of ``scene_titles``.

    Parameters
    ----------
    items : list of ViewerItem
        At least one; each with ``len(scene_titles)`` layers.
    faces : list of (F_s, 3) int
        Triangles of each scene's mesh.
    scene_titles : list of str
        One or two titles.
    div_id : str
        HTML id of the figure (unique in the page).
    vmax_mm : float
        Top of the shared distance colour scale.
    label : str
        What an item is ("scan", "frame"), for the picker's label.
    """
    import plotly.graph_objects as go

    n_scenes = len(scene_titles)
    scenes = ["scene"] + [f"scene{s + 1}" for s in range(1, n_scenes)]
    traces = []
    for s, scene in enumerate(scenes):
        traces.extend(_traces(items[0].layers[s], np.asarray(faces[s]), scene, vmax_mm, s == 0))
    traces.append(_legend_entry())  # after the per-scene traces the picker restyles
    width = 1.0 / n_scenes
    layout = base_layout(
        height=height, margin={"l": 0, "r": 0, "t": 30, "b": 0},
        legend={"orientation": "h", "y": 1.0, "yanchor": "bottom", "x": 0},
        coloraxis={"cmin": -_NAN_FRACTION * vmax_mm, "cmax": vmax_mm,
                   "colorscale": _colorscale(), "colorbar": {
                       "title": {"text": "distance (mm)", "side": "right"}, "len": 0.8,
                       "tickvals": [-_NAN_FRACTION * vmax_mm / 2,
                                    *np.linspace(0, vmax_mm, 5).tolist()],
                       "ticktext": ["no data", *(f"{t:g}" for t in np.linspace(0, vmax_mm, 5))],
                   }},
        annotations=[{"text": title, "showarrow": False, "xref": "paper", "yref": "paper",
                      "x": (s + 0.5) * width, "y": 0.98, "xanchor": "center",
                      "font": {"size": 14}} for s, title in enumerate(scene_titles)],
    )
    for s, scene in enumerate(scenes):
        axis = {"visible": False}
        # true proportions, enlarged: an orthographic view zooms through the aspect ratio,
        # and "data" leaves room for any rotation of the bounding box (a small head)
        extent = np.ptp(np.asarray(items[0].layers[s].vertices, dtype=np.float64), axis=0)
        ratio = _ZOOM * extent / max(float(extent.max()), 1e-9)
        layout[scene] = {
            "domain": {"x": [s * width, (s + 1) * width], "y": [0, 0.95]},
            "aspectmode": "manual", "dragmode": "orbit",
            "aspectratio": dict(zip("xyz", ratio.tolist(), strict=True)),
            "camera": {"up": {"x": 0, "y": 1, "z": 0}, "eye": {"x": 0.0, "y": 0.05, "z": 0.85},
                       "projection": {"type": "orthographic"}},
            "xaxis": axis, "yaxis": axis, "zaxis": axis,
        }
    figure = go.Figure(data=traces, layout=layout)
    # the first item is in the figure itself; the page keeps its arrays for switching back
    payload = [None, *(_item_payload(item) for item in items[1:])]
    options = "".join(f'<option value="{k}">{html.escape(item.name)}</option>'
                      for k, item in enumerate(items))
    picker = (f'<label class="picker">{html.escape(label)}: <select id="{div_id}-pick" '
              f'data-viewer="{div_id}">{options}</select></label>' if len(items) > 1 else "")
    data = json.dumps({"items": payload, "scenes": scenes, "vmax": vmax_mm,
                       "nan": -_NAN_FRACTION * vmax_mm}, separators=(",", ":"))
    return (f'<div class="viewer">{picker}{figure_html(figure, div_id)}'
            f'<script type="application/json" id="{div_id}-data">{data}</script>'
            f"<script>facefitViewer({json.dumps(div_id)});</script></div>")


def _colorscale() -> list:
    """Grey below 0 (no data), then YlOrRd from 0 to the top."""
    start = _NAN_FRACTION / (1 + _NAN_FRACTION)
    scale = [[0.0, _NO_DATA], [start * 0.999, _NO_DATA]]
    for k, colour in enumerate(_YLORRD):
        scale.append([start + (1 - start) * k / (len(_YLORRD) - 1), colour])
    return scale


#: The viewer's script, included once per page (after plotly.js).
VIEWER_JS = r"""
function facefitDecode(a){
  var bin=atob(a.b), n=bin.length/2, buf=new ArrayBuffer(bin.length), u=new Uint8Array(buf);
  for(var i=0;i<bin.length;i++){u[i]=bin.charCodeAt(i);}
  var q=new Int16Array(buf), out=new Float32Array(n);
  for(var k=0;k<n;k++){out[k]=q[k]===-32768?NaN:q[k]*a.s;}
  return out;
}
function facefitXYZ(a){
  var f=facefitDecode(a), n=f.length/3, x=new Float32Array(n), y=new Float32Array(n),
      z=new Float32Array(n);
  for(var k=0;k<n;k++){x[k]=f[3*k];y[k]=f[3*k+1];z[k]=f[3*k+2];}
  return [x,y,z];
}
function facefitColour(a,nan){
  var c=facefitDecode(a);
  for(var k=0;k<c.length;k++){if(isNaN(c[k])){c[k]=nan;}}
  return c;
}
function facefitViewer(id){
  var gd=document.getElementById(id);
  var data=JSON.parse(document.getElementById(id+'-data').textContent);
  var pick=document.getElementById(id+'-pick');
  if(pick){
    var first=gd.data.slice(0,data.items[1].length).map(function(t){
      var upd={x:[t.x],y:[t.y],z:[t.z]};
      if(t.type==='mesh3d'){upd.intensity=[t.intensity];}
      else if(t.marker&&typeof t.marker.color==='object'){upd['marker.color']=[t.marker.color];}
      if(t.text){upd.text=[t.text];}
      return upd;
    });
    pick.addEventListener('change',function(){
      var item=data.items[+pick.value];
      if(item===null){first.forEach(function(upd,k){Plotly.restyle(gd,upd,[k]);});return;}
      item.forEach(function(t,k){
        var xyz=facefitXYZ(t.xyz), upd={x:[xyz[0]],y:[xyz[1]],z:[xyz[2]]};
        if(t.c){var c=facefitColour(t.c,data.nan);
          if(gd.data[k].type==='mesh3d'){upd.intensity=[c];}else{upd['marker.color']=[c];}}
        if(t.t){upd.text=[t.t];}
        Plotly.restyle(gd,upd,[k]);
      });
    });
  }
  if(data.scenes.length>1){
    var syncing=false;
    gd.on('plotly_relayout',function(ev){
      if(syncing){return;}
      data.scenes.forEach(function(s){
        var cam=ev[s+'.camera'];
        if(!cam){return;}
        var upd={};
        data.scenes.forEach(function(o){if(o!==s){upd[o+'.camera']=cam;}});
        syncing=true;
        Plotly.relayout(gd,upd).then(function(){syncing=false;});
      });
    });
  }
}
"""
