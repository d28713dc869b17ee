// One sign-in per browser session (tab): the token typed at the top of any page is checked with GET /me, kept in
// sessionStorage, and sent by every form of the dashboard through window.feudalnavAuth; "sign out" forgets it.
(function () {
  const KEY = 'feudalnav_token';
  const $ = id => document.getElementById(id);
  const form = $('signin'), who = $('signin-who'), input = $('signin-token'), go = $('signin-go'), out = $('signin-out');
  const token = () => sessionStorage.getItem(KEY) || '';
  async function me(t) {
    const r = await fetch('/me', { headers: { 'Authorization': 'Bearer ' + t } });
    return [r, await r.json().catch(() => ({}))];
  }
  function show(user, message) {
    who.textContent = user ? `signed in as ${user.name} (${user.role})` : (message || '');
    who.className = user ? 'ok' : (message ? 'bad' : '');
    input.hidden = go.hidden = !!user; out.hidden = !user;
    if (user) input.value = '';
  }
  form.addEventListener('submit', async (ev) => {
    ev.preventDefault();
    const t = input.value.trim();
    if (!t) { show(null, 'type your token'); return; }
    try {
      const [r, j] = await me(t);
      if (r.ok) { sessionStorage.setItem(KEY, t); show(j); } else { show(null, `refused (${r.status}): ${j.message || ''}`); }
    } catch (e) { show(null, 'api unreachable: ' + e); }
  });
  out.addEventListener('click', () => { sessionStorage.removeItem(KEY); show(null); });
  if (token()) {
    me(token()).then(([r, j]) => { if (r.ok) show(j); else { sessionStorage.removeItem(KEY); show(null, `signed out (${j.message || r.status})`); } })
      .catch(() => {});
  }
  window.feudalnavAuth = {
    signedIn: () => !!token(),
    headers: () => ({ 'Authorization': 'Bearer ' + token(), 'Content-Type': 'application/json' }),
    ask: () => { show(null, 'sign in first'); input.focus(); },
  };
})();
