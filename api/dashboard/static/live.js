// The live partner panel of a human-feedback episode: polls GET /episodes/{id}/live twice a second, draws the
// robot's view, the goal and the agent's landmark graph, and sends toward / away through POST /jobs/{id}/interventions.
(function () {
  const panel = document.getElementById('live');
  const EP = Number(panel.dataset.episode), JOB = Number(panel.dataset.job), KEY = panel.dataset.key;
  const $ = id => document.getElementById(id);
  const SVG = 'http://www.w3.org/2000/svg';
  let running = false;
  function el(name, attrs) { const e = document.createElementNS(SVG, name); for (const k in attrs) e.setAttribute(k, attrs[k]); return e; }
  function draw(nodes, current) {
    const svg = $('live-graph'), sel = $('live-node'), keep = sel.value;
    svg.replaceChildren();
    if (!nodes.length) return;
    const xs = nodes.map(n => n.x_m), ys = nodes.map(n => n.y_m);
    const x0 = Math.min(...xs), x1 = Math.max(...xs), y0 = Math.min(...ys), y1 = Math.max(...ys);
    const sc = Math.min(280 / Math.max(x1 - x0, 1), 200 / Math.max(y1 - y0, 1));
    const px = n => [20 + (n.x_m - x0) * sc, 220 - (n.y_m - y0) * sc];
    for (let i = 1; i < nodes.length; i++) {
      const [a, b] = px(nodes[i - 1]), [c, d] = px(nodes[i]);
      svg.appendChild(el('line', { x1: a, y1: b, x2: c, y2: d, stroke: '#bbb' }));
    }
    for (const n of nodes) {
      const [a, b] = px(n), g = el('g', { style: 'cursor:pointer', 'class': 'node', 'data-node': n.node_id });
      g.appendChild(el('circle', { cx: a, cy: b, r: 9, fill: n.node_id === current ? '#d33' : '#48c' }));
      const t = el('text', { x: a, y: b + 4, 'font-size': 10, 'text-anchor': 'middle', fill: '#fff' });
      t.textContent = n.node_id; g.appendChild(t);
      g.addEventListener('click', () => { sel.value = String(n.node_id); });
      svg.appendChild(g);
    }
    sel.replaceChildren(...nodes.map(n => { const o = document.createElement('option'); o.value = n.node_id;
      o.textContent = n.node_id + (n.node_id === current ? ' (here)' : ''); return o; }));
    if (keep !== '' && nodes.some(n => String(n.node_id) === keep)) sel.value = keep;
  }
  async function poll() {
    try {
      const r = await fetch(`/episodes/${EP}/live`); const v = await r.json();
      if (r.ok) {
        running = true;
        const conf = v.goal_confidence == null ? '' : ` · goal confidence ${v.goal_confidence.toFixed(2)}`;
        $('live-status').textContent = `step ${v.step_index} · ${v.landmarks.length} landmark nodes · at node ${v.current_node ?? '-'}${conf}`;
        $('live-view').src = 'data:image/jpeg;base64,' + v.view_jpeg; $('live-goal').src = 'data:image/jpeg;base64,' + v.goal_jpeg;
        draw(v.landmarks, v.current_node);
      } else {
        $('live-status').textContent = v.message || r.statusText;
        if (running && r.status === 409) { location.reload(); return; }
      }
    } catch (e) { $('live-status').textContent = 'api unreachable: ' + e; }
    setTimeout(poll, 500);
  }
  async function send(kind) {
    if (!window.feudalnavAuth.signedIn()) { $('live-msg').textContent = 'sign in first (top of the page)'; window.feudalnavAuth.ask(); return; }
    const node = $('live-node').value;
    if (node === '') { $('live-msg').textContent = 'no landmark node yet'; return; }
    const r = await fetch(`/jobs/${JOB}/interventions`, { method: 'POST',
      headers: window.feudalnavAuth.headers(),
      body: JSON.stringify({ episode_key: KEY, node_id: Number(node), kind: kind }) });
    const j = await r.json().catch(() => ({}));
    $('live-msg').textContent = r.ok ? `sent: ${kind} node ${j.node_id}` : `refused (${r.status}): ${j.message || JSON.stringify(j)}`;
  }
  panel.querySelectorAll('button[data-kind]').forEach(b => b.addEventListener('click', () => send(b.dataset.kind)));
  poll();
})();
