// surgscene dashboard: watches one session over /v1/sessions/{id}/watch?frames=1 and shows the
// current frame with its boxes, the interaction graph, the caption, a timeline and live
// indicators. Plain JavaScript, no dependencies (served from the binary, no network beyond it).
'use strict';

(() => {
  const $ = (id) => document.getElementById(id);
  const params = new URLSearchParams(location.search);

  const WINDOW_MS = 5000;        // fps over the last 5 s
  const LATENCY_WINDOW = 100;    // latency percentiles over the last 100 reports
  const STALE_MS = 3000;         // connected but no report for this long: say so
  const TIMELINE_MAX = 200;
  const SESSIONS_POLL_MS = 5000;

  // One colour per node class (index as in labels::NODE_CLASSES); tissue is class 0.
  const CLASS_COLORS = {
    kidney: '#f472b6', tissue: '#f472b6',
    bipolar_forceps: '#38bdf8', prograsp_forceps: '#a78bfa', large_needle_driver: '#facc15',
    monopolar_curved_scissors: '#fb923c', ultrasound_probe: '#34d399', suction: '#60a5fa',
    clip_applier: '#f87171', stapler: '#c084fc', maryland_dissector: '#2dd4bf',
    spatulated_monopolar_cautery: '#fbbf24',
  };
  const INTERACTION_COLORS = {
    Idle: '#5b6b7a', Grasping: '#38bdf8', Retraction: '#a78bfa', Tissue_Manipulation: '#2dd4bf',
    Tool_Manipulation: '#818cf8', Cutting: '#fb923c', Cauterization: '#f87171', Suction: '#60a5fa',
    Looping: '#facc15', Suturing: '#34d399', Clipping: '#f472b6', Staple: '#c084fc',
    Ultrasound_Sensing: '#4ade80',
  };
  const classColor = (label) => CLASS_COLORS[label] || '#cbd5e1';
  const interactionColor = (label) => INTERACTION_COLORS[label] || '#cbd5e1';
  const pretty = (s) => String(s).replace(/_/g, ' ');
  const isTissue = (label) => label === 'kidney' || label === 'tissue';

  const state = {
    session: null,
    token: params.get('token') || '',
    ws: null,
    attempt: 0,
    retryAt: 0,
    retryTimer: null,
    connState: 'idle',
    openedOnce: false,
    failuresBeforeOpen: 0,
    // Per connection:
    received: 0,
    dropped: 0,
    lagged: 0,
    lastSeq: null,
    resync: true,
    lastReportAt: 0,
    arrivals: [],   // [arrival ms, seq or null, arrival minus end-to-end latency]
    latencies: [],  // timings_ms.total of the last reports
    pending: null,  // the report waiting for its preview
    image: null,
    frameSize: null,
    lastKey: null,
    sessionsApi: 'unknown', // 'yes' | 'absent' | 'unauthorized' | 'unknown'
  };

  // ---- small DOM helpers -------------------------------------------------------------
  const SVG_NS = 'http://www.w3.org/2000/svg';
  function svg(tag, attrs, text) {
    const e = document.createElementNS(SVG_NS, tag);
    for (const [k, v] of Object.entries(attrs || {})) e.setAttribute(k, v);
    if (text !== undefined) e.textContent = text;
    return e;
  }
  function html(tag, cls, text) {
    const e = document.createElement(tag);
    if (cls) e.className = cls;
    if (text !== undefined) e.textContent = text;
    return e;
  }
  function setNumber(id, value, digits) {
    const e = $(id);
    if (value === null || value === undefined || !isFinite(value)) {
      e.textContent = '—';
      e.dataset.value = '';
    } else {
      e.textContent = value.toFixed(digits);
      e.dataset.value = String(value);
    }
  }
  const clock = (d) => d.toTimeString().slice(0, 8);
  function authHeaders() {
    return state.token ? { Authorization: 'Bearer ' + state.token } : {};
  }

  // ---- connection state badge ------------------------------------------------------------
  function setConn(s, text) {
    state.connState = s;
    const badge = $('conn');
    badge.dataset.state = s;
    $('conn-text').textContent = text;
  }

  // ---- statistics ------------------------------------------------------------------------
  function quantile(values, q) {
    if (!values.length) return null;
    const v = values.slice().sort((a, b) => a - b);
    return v[Math.min(v.length, Math.max(1, Math.ceil(q * v.length))) - 1];
  }
  function stats(now) {
    const recent = state.arrivals.filter(([t]) => now - t <= WINDOW_MS);
    let fpsIn = null, fpsOut = null;
    if (recent.length >= 2) {
      const span = (recent[recent.length - 1][0] - recent[0][0]) / 1000;
      if (span > 0.3) {
        fpsOut = (recent.length - 1) / span;
        // Input rate from seq numbers over the frames' arrival times at the server (report
        // arrival minus its end-to-end latency), so latency jitter does not skew it.
        const seqs = recent.filter(([, s]) => s !== null);
        if (seqs.length >= 2) {
          const a = seqs[0], b = seqs[seqs.length - 1];
          const sspan = (b[2] - a[2]) / 1000;
          if (sspan > 0.3) fpsIn = (b[1] - a[1]) / sspan;
        }
      }
    } else if (state.received > 0 && now - state.lastReportAt > WINDOW_MS) {
      fpsOut = 0;
    }
    return {
      fpsIn, fpsOut,
      p50: quantile(state.latencies, 0.5),
      p95: quantile(state.latencies, 0.95),
    };
  }
  function renderStats() {
    const s = stats(performance.now());
    setNumber('fps-in', s.fpsIn, 1);
    setNumber('fps-out', s.fpsOut, 1);
    setNumber('lat-p50', s.p50, 0);
    setNumber('lat-p95', s.p95, 0);
    $('dropped').textContent = String(state.dropped);
    $('dropped').dataset.value = String(state.dropped);
    $('dropped').classList.toggle('warn', state.dropped > 0);
    $('received').textContent = String(state.received);
    $('received').dataset.value = String(state.received);
    $('dropped-hint').textContent = state.lagged > 0
      ? `skipped by the server · ${state.lagged} missed by this page`
      : 'frames skipped by the server';
  }

  // ---- frame canvas ------------------------------------------------------------------------
  // The preview's JPEG comment `surgscene-frame WxH` gives the size of the frame the report's
  // boxes refer to (the preview is downscaled).
  function frameSizeFromJpeg(bytes) {
    let i = 2;
    while (i + 4 <= bytes.length && bytes[i] === 0xff) {
      const marker = bytes[i + 1];
      const len = (bytes[i + 2] << 8) | bytes[i + 3];
      if (marker === 0xda) break; // start of scan: no more headers
      if (marker === 0xfe) {
        const text = new TextDecoder().decode(bytes.subarray(i + 4, i + 2 + len));
        const m = /^surgscene-frame (\d+)x(\d+)$/.exec(text);
        if (m) return [Number(m[1]), Number(m[2])];
      }
      i += 2 + len;
    }
    return null;
  }

  function drawFrame() {
    const img = state.image;
    const report = state.shown;
    if (!img) return;
    const canvas = $('frame');
    const stage = $('stage');
    const dpr = window.devicePixelRatio || 1;
    const aspect = img.width / img.height;
    let cw = stage.clientWidth, ch = cw / aspect;
    if (ch > stage.clientHeight) { ch = stage.clientHeight; cw = ch * aspect; }
    canvas.style.width = Math.floor(cw) + 'px';
    canvas.style.height = Math.floor(ch) + 'px';
    canvas.width = Math.max(1, Math.floor(cw * dpr));
    canvas.height = Math.max(1, Math.floor(ch * dpr));
    const g = canvas.getContext('2d');
    g.imageSmoothingQuality = 'high';
    g.drawImage(img, 0, 0, canvas.width, canvas.height);
    $('stage-empty').hidden = true;
    if (!report) return;
    const [fw, fh] = state.frameSize || [img.width, img.height];
    const sx = canvas.width / fw, sy = canvas.height / fh;
    const font = Math.round(12 * dpr);
    g.font = `600 ${font}px Inter, "Segoe UI", Arial, sans-serif`;
    g.textBaseline = 'top';
    // Tissue first (it is usually large), instruments on top.
    const nodes = report.nodes.slice().sort((a, b) => Number(!isTissue(a.label)) - Number(!isTissue(b.label)));
    for (const n of nodes) {
      const [x0, y0, x1, y1] = n.box;
      const x = x0 * sx, y = y0 * sy, w = (x1 - x0 + 1) * sx, h = (y1 - y0 + 1) * sy;
      const color = classColor(n.label);
      g.lineWidth = (isTissue(n.label) ? 1.5 : 2.5) * dpr;
      g.strokeStyle = color;
      g.setLineDash(isTissue(n.label) ? [6 * dpr, 4 * dpr] : []);
      g.strokeRect(x, y, w, h);
      g.setLineDash([]);
      const tags = [pretty(n.label)];
      const edge = report.edges.filter((e) => e.subject === n.index).sort((a, b) => b.score - a.score)[0];
      if (edge) tags.push(`${pretty(edge.label)} ${Math.round(edge.score * 100)}%`);
      let ty = Math.max(0, y - (font + 6 * dpr) * tags.length);
      if (isTissue(n.label)) ty = y + 4 * dpr;
      const tx = Math.min(Math.max(0, x), canvas.width - 10);
      tags.forEach((t, k) => {
        const pad = 4 * dpr;
        const tw = g.measureText(t).width + 2 * pad;
        const bx = Math.min(tx + (isTissue(n.label) ? 4 * dpr : 0), canvas.width - tw);
        g.fillStyle = k === 0 ? color : 'rgba(8, 12, 16, 0.85)';
        g.fillRect(bx, ty, tw, font + 4 * dpr);
        g.fillStyle = k === 0 ? '#06090c' : (edge ? interactionColor(edge.label) : '#fff');
        g.fillText(t, bx + pad, ty + 2 * dpr);
        ty += font + 6 * dpr;
      });
    }
  }

  async function onPreview(buffer) {
    const report = state.pending;
    state.pending = null;
    const bytes = new Uint8Array(buffer);
    let bitmap;
    try {
      bitmap = await createImageBitmap(new Blob([bytes], { type: 'image/jpeg' }));
    } catch (e) {
      return; // a broken preview: keep the last frame
    }
    if (state.image && state.image.close) state.image.close();
    state.image = bitmap;
    state.frameSize = frameSizeFromJpeg(bytes);
    state.shown = report;
    drawFrame();
    const meta = [];
    if (report && report.seq !== undefined && report.seq !== null) meta.push('#' + report.seq);
    if (state.frameSize) meta.push(`${state.frameSize[0]}×${state.frameSize[1]}`);
    meta.push(clock(new Date()));
    $('frame-meta').textContent = meta.join(' · ');
  }

  // ---- interaction graph ------------------------------------------------------------------
  function drawGraph(report) {
    const root = $('graph');
    root.replaceChildren();
    const W = 440, H = 280;
    const instruments = report.nodes.filter((n) => !isTissue(n.label));
    const tissues = report.nodes.filter((n) => isTissue(n.label));
    if (!report.nodes.length) {
      root.append(svg('text', { x: W / 2, y: H / 2, 'text-anchor': 'middle', class: 'placeholder' }, 'No boxes in this frame'));
      $('graph-meta').textContent = '';
      return;
    }
    const pos = new Map();
    const column = (list, x) => list.forEach((n, i) => pos.set(n.index, [x, (H * (i + 1)) / (list.length + 1)]));
    column(instruments, 96);
    column(tissues, W - 80);
    const defs = svg('defs');
    root.append(defs);
    const edgeLayer = svg('g');
    const labelLayer = svg('g');
    const nodeLayer = svg('g');
    root.append(edgeLayer, nodeLayer, labelLayer);
    report.edges.forEach((e, k) => {
      const a = pos.get(e.subject), b = pos.get(e.object);
      if (!a || !b) return;
      const color = interactionColor(e.label);
      const idle = e.label === 'Idle';
      const mx = (a[0] + b[0]) / 2;
      const d = `M ${a[0] + 16} ${a[1]} C ${mx} ${a[1]}, ${mx} ${b[1]}, ${b[0] - 26} ${b[1]}`;
      const id = 'arrow' + k;
      const marker = svg('marker', { id, viewBox: '0 0 10 10', refX: 8, refY: 5, markerWidth: 6, markerHeight: 6, orient: 'auto-start-reverse' });
      marker.append(svg('path', { d: 'M 0 0 L 10 5 L 0 10 z', fill: color }));
      defs.append(marker);
      edgeLayer.append(svg('path', {
        d, class: 'edge' + (idle ? ' idle' : ''), stroke: color,
        'stroke-width': (1.5 + 4 * e.score).toFixed(2), 'stroke-opacity': (0.45 + 0.55 * e.score).toFixed(2),
        'marker-end': `url(#${id})`,
      }));
      // Label at the curve's middle (t = 0.5 of the cubic).
      const lx = (a[0] + 16 + 3 * mx + 3 * mx + b[0] - 26) / 8, ly = (a[1] + 3 * a[1] + 3 * b[1] + b[1]) / 8;
      const g = svg('g', { class: 'edge-label', 'data-interaction': e.label });
      const name = svg('tspan', {}, pretty(e.label) + ' ');
      const score = svg('tspan', { class: 'score' }, e.score.toFixed(2));
      const t = svg('text', { x: lx, y: ly + 4, 'text-anchor': 'middle' });
      t.append(name, score);
      const w = 10 + 6.6 * (pretty(e.label).length + 5);
      g.append(svg('rect', { x: lx - w / 2, y: ly - 10, width: w, height: 20, rx: 6 }), t);
      g.querySelector('rect').setAttribute('stroke', color);
      labelLayer.append(g);
    });
    for (const n of report.nodes) {
      const p = pos.get(n.index);
      const color = classColor(n.label);
      const tissue = isTissue(n.label);
      const r = tissue ? 24 : 15;
      nodeLayer.append(svg('circle', { cx: p[0], cy: p[1], r, fill: color, 'fill-opacity': 0.18, stroke: color, 'stroke-width': 2.5 }));
      const label = pretty(n.label);
      if (tissue) {
        nodeLayer.append(svg('text', { x: p[0], y: p[1] + r + 15, 'text-anchor': 'middle', class: 'node-label' }, label));
        nodeLayer.append(svg('text', { x: p[0], y: p[1] + r + 28, 'text-anchor': 'middle', class: 'node-sub' }, 'tissue'));
      } else {
        const words = label.split(' ');
        const half = Math.ceil(words.length / 2);
        const lines = words.length > 1 ? [words.slice(0, half).join(' '), words.slice(half).join(' ')] : [label];
        lines.forEach((l, i) => nodeLayer.append(svg('text', {
          x: p[0] - r - 8, y: p[1] + 4 + (i - (lines.length - 1) / 2) * 14, 'text-anchor': 'end', class: 'node-label',
        }, l)));
      }
    }
    const active = report.edges.filter((e) => e.label !== 'Idle').length;
    $('graph-meta').textContent = `${instruments.length} instrument${instruments.length === 1 ? '' : 's'} · ${active} active interaction${active === 1 ? '' : 's'}`;
  }

  // ---- timeline -------------------------------------------------------------------------------
  function addTimeline(entry) {
    const list = $('timeline');
    const li = html('li', entry.event ? 'event' : '');
    li.append(html('span', 't', clock(new Date())), html('span', 's', entry.seq !== undefined && entry.seq !== null ? '#' + entry.seq : ''));
    const c = html('span', 'c', entry.text);
    if (entry.chips && entry.chips.length) {
      const chips = html('span', 'chips');
      for (const ch of entry.chips) chips.append(html('span', 'chip', ch));
      c.append(chips);
    }
    li.append(c);
    list.prepend(li);
    while (list.children.length > TIMELINE_MAX) list.lastChild.remove();
  }
  function noteChange(report) {
    const chips = report.edges
      .filter((e) => e.label !== 'Idle')
      .map((e) => {
        const s = report.nodes.find((n) => n.index === e.subject);
        return `${s ? pretty(s.label) : '?'} · ${pretty(e.label)}`;
      });
    const key = report.caption + '|' + chips.join(',');
    if (key === state.lastKey) return;
    state.lastKey = key;
    addTimeline({ seq: report.seq, text: report.caption, chips });
  }

  // ---- messages ---------------------------------------------------------------------------------
  function onReport(r) {
    const now = performance.now();
    if (typeof r.seq === 'number') {
      if (state.lastSeq !== null && !state.resync) {
        if (r.seq > state.lastSeq + 1) state.dropped += r.seq - state.lastSeq - 1;
      }
      if (state.lastSeq !== null && r.seq <= state.lastSeq) {
        // The source restarted its numbering: start the input rate afresh.
        state.arrivals = [];
      }
      state.lastSeq = r.seq;
      state.resync = false;
    }
    state.received += 1;
    state.lastReportAt = now;
    const total = r.timings_ms && r.timings_ms.total;
    state.arrivals.push([now, typeof r.seq === 'number' ? r.seq : null, now - (typeof total === 'number' ? total : 0)]);
    while (state.arrivals.length && now - state.arrivals[0][0] > WINDOW_MS) state.arrivals.shift();
    if (typeof total === 'number') {
      state.latencies.push(total);
      if (state.latencies.length > LATENCY_WINDOW) state.latencies.shift();
    }
    state.pending = r;
    $('caption').textContent = r.caption || '—';
    $('caption').dataset.seq = r.seq === undefined ? '' : String(r.seq);
    drawGraph(r);
    noteChange(r);
    if (r.model) $('model').textContent = `Model ${r.model.name} · weights ${r.model.weights_hash}`;
    if (state.connState !== 'live') setConn('live', 'Live');
    renderStats();
  }

  function onMessage(ev) {
    if (typeof ev.data !== 'string') {
      onPreview(ev.data);
      return;
    }
    let m;
    try { m = JSON.parse(ev.data); } catch (e) { return; }
    if (m.type === 'report') onReport(m);
    else if (m.type === 'lagged') {
      // This page fell behind: the seq gap that follows is ours, not the server's.
      state.lagged += m.missed;
      state.resync = true;
    } else if (m.type === 'watching') {
      setConn('stale', 'Connected · waiting for frames');
    }
  }

  // ---- socket with reconnect -------------------------------------------------------------------
  function resetCounters() {
    Object.assign(state, {
      received: 0, dropped: 0, lagged: 0, lastSeq: null, resync: true, lastReportAt: 0,
      arrivals: [], latencies: [], pending: null, lastKey: null,
    });
    renderStats();
  }

  function connect() {
    clearTimeout(state.retryTimer);
    if (!state.session) return;
    const proto = location.protocol === 'https:' ? 'wss:' : 'ws:';
    let url = `${proto}//${location.host}/v1/sessions/${encodeURIComponent(state.session)}/watch?frames=1`;
    if (state.token) url += '&token=' + encodeURIComponent(state.token);
    setConn('connecting', state.attempt ? `Reconnecting… (try ${state.attempt + 1})` : 'Connecting…');
    const ws = new WebSocket(url);
    ws.binaryType = 'arraybuffer';
    state.ws = ws;
    let opened = false;
    ws.onopen = () => {
      opened = true;
      if (state.attempt > 0) addTimeline({ event: true, text: 'Reconnected' });
      state.attempt = 0;
      state.failuresBeforeOpen = 0;
      // It opened without a key: the failures were the server being away, not auth.
      if (!state.token && state.sessionsApi !== 'unauthorized') $('token-input').hidden = true;
      resetCounters();
    };
    ws.onmessage = (ev) => { if (state.ws === ws) onMessage(ev); };
    ws.onclose = () => {
      if (state.ws !== ws) return; // replaced on purpose
      state.ws = null;
      if (opened) addTimeline({ event: true, text: 'Connection lost' });
      else state.failuresBeforeOpen += 1;
      // A socket that never opens repeatedly may need a key (the browser hides the 401).
      if (state.failuresBeforeOpen >= 2) $('token-input').hidden = false;
      scheduleReconnect();
    };
  }

  function scheduleReconnect() {
    const base = Math.min(10000, 500 * 2 ** state.attempt);
    const delay = base * (0.8 + 0.4 * Math.random());
    state.attempt += 1;
    state.retryAt = performance.now() + delay;
    state.retryTimer = setTimeout(connect, delay);
    tickBadge();
  }

  function tickBadge() {
    const now = performance.now();
    if (!state.ws && state.retryAt > now) {
      setConn('reconnecting', `Reconnecting in ${Math.ceil((state.retryAt - now) / 1000)} s`);
    } else if (state.connState === 'live' && now - state.lastReportAt > STALE_MS) {
      setConn('stale', 'Connected · no frames');
    }
  }

  // ---- sessions ------------------------------------------------------------------------------------
  function watch(session) {
    session = (session || '').trim();
    if (!session) return;
    if (state.ws) { const old = state.ws; state.ws = null; old.close(); }
    state.session = session;
    state.attempt = 0;
    state.image = null;
    state.shown = null;
    $('stage-empty').hidden = false;
    $('frame').getContext('2d').clearRect(0, 0, $('frame').width, $('frame').height);
    $('caption').textContent = '—';
    $('timeline').replaceChildren();
    $('graph').replaceChildren();
    $('frame-meta').textContent = '—';
    $('session-input').value = session;
    const q = new URLSearchParams(location.search);
    q.set('session', session);
    history.replaceState(null, '', '?' + q.toString());
    resetCounters();
    checkReport();
    connect();
  }

  async function checkReport() {
    const link = $('report-link');
    const session = state.session;
    const url = `/v1/sessions/${encodeURIComponent(session)}/report?format=html`;
    link.href = url;
    try {
      const r = await fetch(url, { headers: authHeaders() });
      link.hidden = !(r.ok && state.session === session);
    } catch (e) {
      link.hidden = true;
    }
  }

  async function refreshSessions() {
    let r;
    try {
      r = await fetch('/v1/sessions', { headers: authHeaders() });
    } catch (e) {
      return;
    }
    const select = $('session-select');
    if (r.status === 404) {
      // This server keeps no session list: type a session id instead.
      state.sessionsApi = 'absent';
      select.hidden = true;
      return;
    }
    if (r.status === 401) {
      state.sessionsApi = 'unauthorized';
      $('token-input').hidden = false;
      return;
    }
    if (!r.ok) return;
    let body;
    try { body = await r.json(); } catch (e) { return; }
    const sessions = (body && Array.isArray(body.sessions)) ? body.sessions : [];
    state.sessionsApi = 'yes';
    sessions.sort((a, b) => Number(!!b.live) - Number(!!a.live) || String(b.last_frame_at || '').localeCompare(String(a.last_frame_at || '')));
    const current = state.session;
    select.replaceChildren();
    select.append(new Option('— pick a session —', ''));
    for (const s of sessions) {
      const label = `${s.id}${s.live ? ' · live' : ''}${typeof s.frames_processed === 'number' ? ` · ${s.frames_processed} frames` : ''}`;
      const o = new Option(label, s.id);
      if (s.id === current) o.selected = true;
      select.append(o);
    }
    select.hidden = sessions.length === 0;
    // The session's report may appear once the store has recorded it.
    if (state.session && $('report-link').hidden) checkReport();
    if (!state.session) {
      const live = sessions.find((s) => s.live);
      if (live) watch(live.id);
    }
  }

  // ---- start -----------------------------------------------------------------------------------------
  $('session-form').addEventListener('submit', (ev) => {
    ev.preventDefault();
    const t = $('token-input').value.trim();
    if (t) state.token = t;
    watch($('session-input').value);
  });
  $('session-select').addEventListener('change', (ev) => { if (ev.target.value) watch(ev.target.value); });
  window.addEventListener('resize', drawFrame);
  setInterval(() => { tickBadge(); renderStats(); }, 1000);
  setInterval(refreshSessions, SESSIONS_POLL_MS);

  // For tests and debugging: the numbers the page shows, unrounded.
  window.surgscene = {
    snapshot: () => ({ ...stats(performance.now()), received: state.received, dropped: state.dropped, lagged: state.lagged, lastSeq: state.lastSeq, conn: state.connState, session: state.session }),
  };

  const initial = params.get('session');
  refreshSessions().then(() => {
    // Without ?session= and without a live session listed, show the demo source's session.
    if (!state.session) watch(initial || 'demo');
  });
  if (initial) watch(initial);
})();
