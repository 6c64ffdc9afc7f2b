"""The viewer's page and script. The script reads ``site.json``, builds a Cesium viewer that asks nothing of
the network (NaturalEarthII shipped with Cesium, the ellipsoid as terrain, no geocoder or layer picker),
adds the 3D Tiles and imagery layers, frames the site, and sets ``document.title`` to ``READY`` once every
tileset and the globe are loaded. ``window.gsrecon`` then holds the window positions of the buildings'
roof probes, ``pickAt(x, y)``, the attributes of the building under a window position (what a click
shows), and ``showBuildings(flag)``, which shows or hides the buildings and resolves once redrawn."""

INDEX_HTML = """<!DOCTYPE html>
<html lang="en">
<head>
<meta charset="utf-8">
<title>loading</title>
<link rel="icon" href="data:,">
<link rel="stylesheet" href="Cesium/Widgets/widgets.css">
<style>
html, body, #cesiumContainer { width: 100%; height: 100%; margin: 0; padding: 0; overflow: hidden; }
#panel { position: absolute; top: 8px; left: 8px; background: rgba(30, 30, 30, 0.85); color: #eee;
  font: 13px system-ui, sans-serif; padding: 8px 10px; border-radius: 4px; max-width: 420px; }
#panel label { display: block; } #note { color: #fc6; margin: 4px 0; } #info { margin-top: 6px; }
#info td { padding: 0 6px 0 0; }
</style>
<script src="Cesium/Cesium.js"></script>
</head>
<body>
<div id="cesiumContainer"></div>
<div id="panel"><b id="heading"></b><div id="note"></div><div id="layers"></div><div id="info">Click a
building for its attributes.</div></div>
<script src="app.js"></script>
</body>
</html>
"""

APP_JS = r"""'use strict';
(async function () {
  const site = await (await fetch('site.json')).json();
  document.getElementById('heading').textContent = site.title;
  document.getElementById('note').textContent = site.placement;
  const viewer = new Cesium.Viewer('cesiumContainer', {
    baseLayer: Cesium.ImageryLayer.fromProviderAsync(
      Cesium.TileMapServiceImageryProvider.fromUrl(Cesium.buildModuleUrl('Assets/Textures/NaturalEarthII'))),
    terrainProvider: new Cesium.EllipsoidTerrainProvider(),
    baseLayerPicker: false, geocoder: false, timeline: false, animation: false, sceneModePicker: false,
    navigationHelpButton: false, homeButton: false, fullscreenButton: false, infoBox: false,
    selectionIndicator: false, contextOptions: { webgl: { preserveDrawingBuffer: true } },
  });
  const scene = viewer.scene;
  scene.globe.depthTestAgainstTerrain = false;
  const box = document.getElementById('layers');
  const toggle = (name, show, set) => {
    const label = document.createElement('label');
    const input = document.createElement('input');
    input.type = 'checkbox'; input.checked = show;
    input.onchange = () => set(input.checked);
    label.appendChild(input); label.appendChild(document.createTextNode(' ' + name)); box.appendChild(label);
  };
  const tilesets = [];
  for (const layer of site.layers) {
    if (layer.kind === 'imagery') {
      const provider = await Cesium.SingleTileImageryProvider.fromUrl(layer.url, {
        rectangle: Cesium.Rectangle.fromDegrees(...layer.rect) });
      const il = viewer.imageryLayers.addImageryProvider(provider);
      il.alpha = layer.alpha; il.show = layer.show;
      toggle(layer.name, layer.show, (v) => { il.show = v; });
    } else {
      const ts = await Cesium.Cesium3DTileset.fromUrl(layer.url);
      ts.show = layer.show;
      scene.primitives.add(ts);
      tilesets.push({ layer, ts });
      toggle(layer.name, layer.show, (v) => { ts.show = v; });
    }
  }
  const transform = Cesium.Matrix4.fromArray(site.transform);
  const main = tilesets.find((t) => t.layer.features) || tilesets[0];
  if (main) {
    const bs = main.ts.boundingSphere;
    viewer.camera.viewBoundingSphere(bs, new Cesium.HeadingPitchRange(0.0, Cesium.Math.toRadians(-55),
      Math.max(bs.radius * 3.0, 60)));
    viewer.camera.lookAtTransform(Cesium.Matrix4.IDENTITY);
  }
  const toWindow = Cesium.SceneTransforms.worldToWindowCoordinates || Cesium.SceneTransforms.wgs84ToWindowCoordinates;
  const featureOf = (picked) => {
    if (!(picked instanceof Cesium.Cesium3DTileFeature)) return null;
    const t = tilesets.find((x) => x.ts === picked.tileset);
    return t && t.layer.features ? t.layer.features[picked.featureId] : null;
  };
  const pickAt = (x, y) => featureOf(scene.pick(new Cesium.Cartesian2(x, y)));
  const show = (f) => {
    const info = document.getElementById('info');
    if (!f) { info.textContent = 'No building there.'; return; }
    info.innerHTML = '<table>' + Object.entries(f).filter(([k]) => k !== 'probe_enu').map(([k, v]) =>
      '<tr><td>' + k + '</td><td>' + (v === null ? '-' : v) + '</td></tr>').join('') + '</table>';
  };
  new Cesium.ScreenSpaceEventHandler(scene.canvas).setInputAction((e) => show(pickAt(e.position.x, e.position.y)),
    Cesium.ScreenSpaceEventType.LEFT_CLICK);
  const loaded = (ts) => new Promise((resolve) => {
    if (ts.tilesLoaded) { resolve(); return; }
    const remove = ts.allTilesLoaded.addEventListener(() => { remove(); resolve(); });
  });
  await Promise.all(tilesets.filter((t) => t.ts.show).map((t) => loaded(t.ts)));
  await new Promise((resolve) => {
    const check = () => (scene.globe.tilesLoaded ? resolve() : setTimeout(check, 250));
    check();
  });
  await new Promise((resolve) => { const r = scene.postRender.addEventListener(() => { r(); resolve(); });
    scene.requestRender(); });
  const probes = [];
  for (const t of tilesets.filter((x) => x.layer.features && x.ts.show)) {
    t.layer.features.forEach((f, i) => {
      if (!f.probe_enu) return;
      const world = Cesium.Matrix4.multiplyByPoint(transform, Cesium.Cartesian3.fromArray(f.probe_enu),
        new Cesium.Cartesian3());
      const w = toWindow(scene, world);
      if (w) probes.push({ id: f.id, index: i, x: w.x, y: w.y });
    });
  }
  const panel = document.getElementById('panel').getBoundingClientRect();
  const showBuildings = (show) => new Promise((resolve) => {
    tilesets.filter((t) => t.layer.features).forEach((t) => { t.ts.show = show; });
    const r = scene.postRender.addEventListener(() => { r(); resolve(true); });
    scene.requestRender();
  });
  window.gsrecon = { site, viewer, probes, pickAt, showBuildings,
    panel: { left: panel.left, top: panel.top, right: panel.right, bottom: panel.bottom },
    canvas: { width: scene.canvas.width, height: scene.canvas.height,
              clientWidth: scene.canvas.clientWidth, clientHeight: scene.canvas.clientHeight } };
  document.title = 'READY';
})().catch((e) => { console.error('gsrecon viewer: ' + e); document.title = 'ERROR: ' + e; });
"""
