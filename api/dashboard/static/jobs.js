// The jobs page: submit a job through POST /jobs (the field errors beside the fields), cancel through
// DELETE /jobs/{id}, both as the user signed in at the top of the page (auth.js), and reload while jobs run
// unless the form is being filled in.
(function () {
  const form = document.getElementById('submit-form');
  const msg = document.getElementById('submit-msg');
  const auth = window.feudalnavAuth;
  let editing = false;
  form.addEventListener('input', () => { editing = true; });

  function clearErrors() {
    form.querySelectorAll('[data-field]').forEach(el => { el.classList.remove('invalid'); el.querySelector('.err').textContent = ''; });
    msg.textContent = ''; msg.className = '';
  }
  function fieldError(name, text) {
    const el = form.querySelector(`[data-field="${name}"]`);
    if (!el) return false;
    el.classList.add('invalid');
    const err = el.querySelector('.err');
    err.textContent = (err.textContent ? err.textContent + '; ' : '') + text;
    return true;
  }
  function value(v) {  // KEY=VALUE values are JSON when they parse as JSON, else strings (as feudalnav submit)
    try { return JSON.parse(v); } catch (e) { return v; }
  }
  function keyValues(f, field) {  // a textarea of KEY=VALUE lines (or comma-separated) as an object
    const out = {};
    const lines = (f.get(field) || '').split(/[\n,]/).map(s => s.trim()).filter(Boolean);
    for (const line of lines) {
      const i = line.indexOf('=');
      if (i < 1) throw { field, message: `${JSON.stringify(line)}: expected KEY=VALUE` };
      out[line.slice(0, i).trim()] = value(line.slice(i + 1).trim());
    }
    return out;
  }
  function body() {
    const f = new FormData(form);
    const out = { agent: f.get('agent'), split: (f.get('split') || '').trim(), hf_mode: f.get('hf_mode') };
    for (const field of ['variant', 'partner']) {
      const kv = keyValues(f, field);
      if (Object.keys(kv).length) out[field] = kv;
    }
    for (const name of ['checkpoint', 'subset']) { const v = (f.get(name) || '').trim(); if (v) out[name] = v; }
    for (const name of ['max_episodes', 'failures_of', 'seed', 'priority', 'keep_frames']) {
      const v = (f.get(name) || '').trim();
      if (v !== '') out[name] = Number.isFinite(Number(v)) ? Number(v) : v;
    }
    for (const name of ['curvatures', 'difficulties']) { const v = f.getAll(name); if (v.length) out[name] = v; }
    return out;
  }
  form.addEventListener('submit', async (ev) => {
    ev.preventDefault();
    clearErrors();
    if (!auth.signedIn()) { msg.textContent = 'sign in first (top of the page)'; msg.className = 'bad'; auth.ask(); return; }
    let payload;
    try { payload = body(); } catch (e) { fieldError(e.field, e.message); return; }
    msg.textContent = 'submitting...';
    let r, j = {};
    try {
      r = await fetch('/jobs', { method: 'POST', headers: auth.headers(), body: JSON.stringify(payload) });
      j = await r.json().catch(() => ({}));
    } catch (e) { msg.textContent = 'api unreachable: ' + e; msg.className = 'bad'; return; }
    if (r.ok) {
      msg.textContent = `job ${j.id} submitted: ${j.total} episodes`; msg.className = 'ok';
      editing = false;
      setTimeout(() => location.reload(), 600);
      return;
    }
    const detail = Array.isArray(j.detail) ? j.detail : [];
    let placed = false;
    for (const d of detail) {
      const loc = (d.loc || []).filter(p => p !== 'body');
      if (loc.length) placed = fieldError(String(loc[0]), d.msg || 'invalid') || placed;
    }
    msg.textContent = `refused (${r.status}): ${j.message || (typeof j.detail === 'string' ? j.detail : '')}`;
    msg.className = 'bad';
  });
  document.querySelectorAll('button.cancel').forEach(b => b.addEventListener('click', async () => {
    if (!auth.signedIn()) { clearErrors(); msg.textContent = 'sign in first to cancel a job'; msg.className = 'bad'; auth.ask(); return; }
    const r = await fetch(`/jobs/${b.dataset.job}`, { method: 'DELETE', headers: auth.headers() });
    const j = await r.json().catch(() => ({}));
    if (r.ok) { location.reload(); return; }
    clearErrors();
    msg.textContent = `cancel refused (${r.status}): ${j.message || j.detail || ''}`; msg.className = 'bad';
  }));
  // compare: the job ticked first is the reference (without JavaScript the form sends them newest first)
  const ticked = [];
  document.querySelectorAll('#jobs input[name=jobs]').forEach(box => box.addEventListener('change', () => {
    const i = ticked.indexOf(box.value);
    if (i >= 0) ticked.splice(i, 1);
    if (box.checked) ticked.push(box.value);
  }));
  const compare = document.getElementById('compare-form');
  compare.addEventListener('submit', (ev) => {
    if (!ticked.length) return;
    ev.preventDefault();
    location.href = '/dashboard/compare?jobs=' + ticked.join(',');
  });
  const refresh = Number(document.currentScript.dataset.refreshS || 0);
  if (refresh > 0) setInterval(() => { if (!editing && !document.querySelector('#jobs input:checked')) location.reload(); }, refresh * 1000);
})();
