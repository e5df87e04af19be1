/* hevo report: renders the model in #hevo-data; loads rollouts and diffs on demand.
 *
 * Everything from a run (commit messages, diffs, timeline text, case names) reaches the DOM as
 * text (textContent, or esc() in the grid's markup), never as markup. On-demand data comes as
 * JSONP-style scripts (hevoLoad(key, payload)): they load from file:// where fetch() cannot.
 * Under `hevo serve` the page polls api/version and re-renders from api/state when it changes.
 */
(function () {
  'use strict';
  let DATA = JSON.parse(document.getElementById('hevo-data').textContent);
  const S = { run: 0, drawer: null, hidden: new Set(), hl: null, box: null };
  const COLORS = ['#2f6fb3', '#d9822b', '#3a9d5d', '#b8408f', '#6d5bd0', '#8c6d31', '#1f9bb0',
    '#c0392b'];
  const $ = (sel, root) => (root || document).querySelector(sel);
  const SVG = 'http://www.w3.org/2000/svg';

  // ------------------------------------------------------------------ helpers
  function h(tag, attrs, ...kids) {
    const e = document.createElement(tag);
    setAttrs(e, attrs);
    for (const k of kids.flat(4)) {
      if (k === null || k === undefined || k === false) continue;
      e.append(k instanceof Node ? k : document.createTextNode(String(k)));
    }
    return e;
  }
  function s(tag, attrs, ...kids) {
    const e = document.createElementNS(SVG, tag);
    setAttrs(e, attrs);
    for (const k of kids.flat(4)) {
      if (k === null || k === undefined || k === false) continue;
      e.append(k instanceof Node ? k : document.createTextNode(String(k)));
    }
    return e;
  }
  function put(parent, ...kids) {
    for (const k of kids.flat(4)) {
      if (k === null || k === undefined || k === false) continue;
      parent.append(k instanceof Node ? k : document.createTextNode(String(k)));
    }
    return parent;
  }
  function setAttrs(e, attrs) {
    for (const [k, v] of Object.entries(attrs || {})) {
      if (v === null || v === undefined || v === false) continue;
      if (k === 'class') e.setAttribute('class', v);
      else if (k === 'text') e.textContent = v;
      else if (k.startsWith('on')) e.addEventListener(k.slice(2), v);
      else e.setAttribute(k, v === true ? '' : String(v));
    }
  }
  const ESC = { '&': '&amp;', '<': '&lt;', '>': '&gt;', '"': '&quot;', "'": '&#39;' };
  const esc = (x) => String(x).replace(/[&<>"']/g, (c) => ESC[c]);
  const short = (c, k) => (c ? String(c).slice(0, k || 10) : '—');
  const pct = (x) => (x === null || x === undefined || isNaN(x) ? '—' : Math.round(100 * x) + '%');
  const money = (x) => (x ? '$' + Number(x).toFixed(x < 1 ? 4 : 2) : '$0');
  const secs = (x) => (x === null || x === undefined ? '—' : x < 90 ? Number(x).toFixed(1) + ' s'
    : x < 5400 ? (x / 60).toFixed(1) + ' min' : (x / 3600).toFixed(1) + ' h');
  const safeUrl = (u) => (/^https?:\/\//i.test(String(u)) ? String(u) : null);
  const fill = (tpl, vals) => tpl.replace(/\{(\w+)\}/g, (_, k) => encodeURIComponent(vals[k]));
  const rate = (e) => (e && e.n_run ? e.successes / e.n_run : null);
  const KIND = { baseline: 'baseline', promoted: 'promoted', rejected: 'rejected',
    gate: 'gate-rejected', evaluating: 'evaluating', pending: 'pending' };
  const OUTCOME = { '1': 'success', d: 'failure (ended by the agent)', t: 'failure (turn limit)',
    T: 'failure (time limit)', c: 'failure (agent crash)', E: 'infrastructure error',
    s: 'failure (agent stopped)', '0': 'failure', '.': 'not run', r: 'running', g: 'no challenger' };
  const isFail = (c) => c !== '1' && c !== '.' && c !== 'E' && c !== 'r' && c !== 'g' && c !== undefined;

  const partial = (e) => e && e.n && e.n_run < e.n;
  function evalText(e) {
    if (!e) return '—';
    let t = `${e.successes}/${e.n_run}`;
    if (partial(e)) t += ` run of ${e.n}`;
    return t;
  }
  function evalSpan(e) {
    if (!e) return h('span', { class: 'muted' }, '—');
    if (partial(e)) {
      // stopped early: the cases that ran first are not a sample; say what the whole could be
      const lo = e.successes / e.n, hi = (e.successes + e.n - e.n_run) / e.n;
      return h('span', { class: 'ev partial', title: `${e.n - e.n_run} planned cases did not run` +
        (e.stop ? ` (${e.stop})` : '') + '; a rate over the cases that ran first would mislead' },
      evalText(e), ' ', h('span', { class: 'ci' }, `${pct(lo)}–${pct(hi)} if all had run`));
    }
    return h('span', { class: 'ev' }, evalText(e), ' ', h('b', {}, pct(rate(e))), ' ',
      e.ci95 ? h('span', { class: 'ci', title: 'Wilson 95% interval' },
        `[${pct(e.ci95[0])}–${pct(e.ci95[1])}]`) : null);
  }
  function ciText(e) {
    return e && e.ci95 ? ` [${pct(e.ci95[0])}–${pct(e.ci95[1])}]` : '';
  }

  // ------------------------------------------------------------------ on-demand scripts
  const cache = new Map();
  const waiting = new Map();
  window.hevoLoad = function (key, payload) {
    cache.set(key, payload);
    const w = waiting.get(key);
    if (w) { waiting.delete(key); w.forEach((f) => f.ok(payload)); }
  };
  function load(key, url) {
    if (cache.has(key)) return Promise.resolve(cache.get(key));
    return new Promise((ok, fail) => {
      const first = !waiting.has(key);
      if (first) waiting.set(key, []);
      waiting.get(key).push({ ok, fail });
      if (!first) return;
      const el = document.createElement('script');
      el.src = url + (DATA.mode === 'serve' ? (url.includes('?') ? '&' : '?') + 'v=' +
        encodeURIComponent(DATA.version || '') : '');
      const gone = (why) => {
        el.remove();
        const w = waiting.get(key);
        if (w) { waiting.delete(key); w.forEach((f) => f.fail(new Error(why))); }
      };
      el.onerror = () => gone('not found');
      el.onload = () => gone('no data');   // hevoLoad ran first when the file held the data
      document.head.append(el);
    });
  }

  // ------------------------------------------------------------------ tooltip
  const tip = $('#tip');
  function showTip(text, ev) {
    tip.textContent = text;
    tip.hidden = false;
    const x = Math.min(ev.clientX + 14, window.innerWidth - 430);
    tip.style.left = x + 'px';
    tip.style.top = ev.clientY + 16 + 'px';
  }
  const hideTip = () => { tip.hidden = true; };

  // ------------------------------------------------------------------ summary
  function heldoutOf(run, which) {
    const hs = run.heldout || [];
    if (which === 'champion') return hs.find((x) => x.node === 'final champion');
    const b = hs.find((x) => x.node === 'baseline');
    if (b) return b;
    return run.champion === run.baseline ? hs.find((x) => x.node === 'final champion') : null;
  }
  function renderSummary() {
    const body = $('#summary .body');
    body.textContent = '';
    const rows = DATA.runs.map((run, i) => {
      const done = run.rounds.filter((r) => !r.pending);
      const prom = done.filter((r) => r.promoted).length;
      const nodes = (run.heldout || []).filter((x) => x.node !== 'baseline' && x.n_run);
      const rates = nodes.map(rate);
      const mean = rates.length ? rates.reduce((a, b) => a + b, 0) / rates.length : null;
      const c = run.cost;
      return h('tr', { 'data-run': i },
        h('td', { class: 'nowrap' }, h('span', { class: 'swatch', style: `background:${COLORS[i % COLORS.length]}` }),
          h('b', { title: run.dir }, run.name)),
        h('td', {}, run.selector || '—'), h('td', { class: 'num' }, run.b ?? '—'),
        h('td', {}, run.state),
        h('td', {}, evalSpan(run.baseline_eval), ' → ', evalSpan(run.champion_eval)),
        h('td', { class: 'num' }, `${prom} of ${done.length}` +
          (run.rounds_planned && run.rounds_planned !== done.length ? ` (${run.rounds_planned} planned)` : '')),
        h('td', {}, evalSpan(heldoutOf(run, 'baseline'))),
        h('td', {}, evalSpan(heldoutOf(run, 'champion'))),
        h('td', {}, mean === null ? '—' : `${pct(mean)} (${pct(Math.min(...rates))}–` +
          `${pct(Math.max(...rates))}, ${rates.length} node${rates.length > 1 ? 's' : ''})`),
        h('td', { class: 'num' }, `${c.rollouts_run}`, h('div', { class: 'muted small' },
          [c.rollouts_cached ? `${c.rollouts_cached} cached` : null,
            c.rollouts_saved ? `${c.rollouts_saved} saved early` : null].filter(Boolean).join(' · '))),
        h('td', { class: 'num' }, money(c.total_usd)));
    });
    body.append(h('table', { class: 't' },
      h('thead', {}, h('tr', {}, ['campaign', 'selector', 'B', 'state',
        'training: baseline → champion', 'promotions', 'held-out baseline', 'held-out champion',
        'held-out nodes: mean (range)', 'rollouts run', 'cost'].map((x, k) =>
        h('th', { class: k === 2 || k === 5 || k >= 9 ? 'num' : null }, x)))),
      h('tbody', {}, rows)),
      h('p', { class: 'muted' }, 'Rates are successes over the rollouts that ran; brackets are ' +
        'Wilson 95% intervals. An early-stopped challenger shows the cases it ran of those planned.'));
  }

  // ------------------------------------------------------------------ plot
  function renderPlot() {
    const body = $('#plot .body');
    body.textContent = '';
    const runs = DATA.runs;
    const W = 900, H = 320, L = 46, R = 16, T = 12, B = 34;
    let xmax = 1;
    for (const r of runs) {
      for (const rd of r.rounds) xmax = Math.max(xmax, rd.index);
      xmax = Math.max(xmax, r.rounds_planned || 0);
    }
    const X = (t) => L + (W - L - R) * t / (xmax + 0.25);
    const Y = (p) => T + (H - T - B) * (1 - p);
    const svg = s('svg', { viewBox: `0 0 ${W} ${H}`, role: 'img',
      'aria-label': 'training success per round' });
    const ax = s('g', { class: 'axis' });
    for (const p of [0, 0.25, 0.5, 0.75, 1]) {
      ax.append(s('line', { class: 'gridline', x1: L, x2: W - R, y1: Y(p), y2: Y(p) }),
        s('text', { x: L - 6, y: Y(p) + 4, 'text-anchor': 'end' }, `${p * 100}%`));
    }
    const step = Math.max(1, Math.ceil(xmax / 15));
    for (let t = 0; t <= xmax; t += step) {
      ax.append(s('line', { x1: X(t), x2: X(t), y1: Y(0), y2: Y(0) + 4 }),
        s('text', { x: X(t), y: Y(0) + 16, 'text-anchor': 'middle' }, t));
    }
    ax.append(s('line', { x1: L, x2: X(xmax + 0.25), y1: Y(0), y2: Y(0) }),
      s('text', { x: (L + W - R) / 2, y: H - 2, 'text-anchor': 'middle' }, 'round'));
    svg.append(ax);
    runs.forEach((run, i) => {
      if (S.hidden.has(i)) return;
      const col = COLORS[i % COLORS.length];
      const be = run.baseline_eval;
      if (!be || !be.n_run) return;
      const g = s('g', { class: 'run', 'data-run': i });
      const pts = [[0, be]];
      let cur = be;
      for (const rd of run.rounds) {
        if (rd.pending) continue;
        if (rd.promoted && rd.challenger_eval && rd.challenger_eval.n_run) cur = rd.challenger_eval;
        pts.push([rd.index, cur]);
      }
      pts.push([xmax + 0.25, cur]);  // the champion holds to the plot's edge
      for (let k = 0; k + 1 < pts.length; k++) {
        const [t0, e] = pts[k];
        const t1 = pts[k + 1][0];
        if (e.ci95 && t1 > t0) {
          g.append(s('rect', { x: X(t0), width: X(t1) - X(t0), y: Y(e.ci95[1]),
            height: Math.max(0, Y(e.ci95[0]) - Y(e.ci95[1])), fill: col, opacity: 0.09 }));
        }
      }
      let d = `M${X(0)},${Y(rate(be))}`;
      for (let k = 1; k < pts.length; k++) d += ` H${X(pts[k][0])} V${Y(rate(pts[k][1]))}`;
      g.append(s('line', { x1: X(0), x2: X(xmax + 0.25), y1: Y(rate(be)), y2: Y(rate(be)), stroke: col,
        'stroke-dasharray': '2 4', 'stroke-width': 1 }),
      s('path', { d, fill: 'none', stroke: col, 'stroke-width': 2.2, class: 'champ-line' }));
      for (const rd of run.rounds) {
        const e = rd.challenger_eval;
        if (!e || !e.n_run) continue;
        const x = X(rd.index);
        const n = e.n || e.n_run;
        const early = !rd.promoted && !rd.pending && e.n_run < n;
        let y;
        if (early) {
          const champ = rd.champion_eval ? rd.champion_eval.successes : n;
          const lo = e.successes / n;
          const hi = Math.min(e.successes + (n - e.n_run), champ) / n;
          y = Y(lo);
          g.append(s('line', { x1: x, x2: x, y1: Y(lo), y2: Y(hi), stroke: col, 'stroke-width': 2,
            opacity: 0.5 }));
        } else {
          y = Y(rate(e));
          if (e.ci95) {
            g.append(s('line', { x1: x, x2: x, y1: Y(e.ci95[0]), y2: Y(e.ci95[1]), stroke: col,
              'stroke-width': 1, opacity: 0.45 }));
          }
        }
        const hit = s('circle', { class: 'hit', cx: x, cy: y, r: 9, 'data-run': i,
          'data-round': rd.index });
        let mark;
        if (rd.pending) {
          mark = s('circle', { class: 'mark', cx: x, cy: y, r: 4.5, fill: '#fff', stroke: col,
            'stroke-width': 1.6 });
        } else if (rd.promoted) {
          mark = s('path', { class: 'mark', d: `M${x},${y - 6} L${x + 6},${y + 5} L${x - 6},${y + 5} Z`,
            fill: col, stroke: col });
        } else {
          mark = s('path', { class: 'mark', d: `M${x - 4.5},${y - 4.5} L${x + 4.5},${y + 4.5} ` +
            `M${x - 4.5},${y + 4.5} L${x + 4.5},${y - 4.5}`, stroke: col, 'stroke-width': 2,
            opacity: 0.85 });
        }
        const text = `${run.name} · round ${rd.index}: ${rd.pending ? 'evaluating' : rd.decision}\n` +
          `challenger ${short(rd.challenger)} ${evalText(e)}` +
          (partial(e) ? ' (stopped early)' : ` (${pct(rate(e))})${ciText(e)}`) + '\n' +
          `champion ${short(rd.champion)} ${evalText(rd.champion_eval)}${ciText(rd.champion_eval)}` +
          (rd.summary ? `\n${rd.summary}` : '') + (rd.reason ? `\n${rd.reason}` : '');
        hit.addEventListener('mousemove', (ev) => showTip(text, ev));
        hit.addEventListener('mouseleave', hideTip);
        hit.addEventListener('click', () => { S.run = i; renderRun(); openNode(i, rd.challenger); });
        g.append(hit, mark);
      }
      svg.append(g);
    });
    const legend = h('div', { class: 'legend' },
      runs.map((run, i) => h('span', {
        class: 'item' + (S.hidden.has(i) ? ' off' : ''), 'data-run': i,
        title: 'show or hide this run',
        onclick: () => { S.hidden.has(i) ? S.hidden.delete(i) : S.hidden.add(i); renderPlot(); },
      }, h('span', { class: 'swatch', style: `background:${COLORS[i % COLORS.length]}` }),
      `${run.name} (${run.selector || '?'}, B=${run.b ?? '?'})`)),
      h('span', { class: 'muted' }, '▲ promoted · ✕ rejected · ○ evaluating · line: champion · ' +
        'band: its 95% interval · whisker: challenger\'s · faded bar: early-stopped challenger\'s ' +
        'possible range · dotted: baseline'));
    body.append(svg, legend);
  }

  // ------------------------------------------------------------------ run tabs
  function renderTabs() {
    const nav = $('#run-tabs');
    nav.textContent = '';
    if (DATA.runs.length < 2) return;
    DATA.runs.forEach((run, i) => nav.append(h('button', {
      type: 'button', 'aria-selected': i === S.run ? 'true' : 'false', 'data-run': i,
      onclick: () => { S.run = i; renderTabs(); renderRun(); },
    }, h('span', { class: 'swatch', style: `background:${COLORS[i % COLORS.length]}` }), run.name)));
  }

  // ------------------------------------------------------------------ lineage
  function nodeButton(run, n) {
    const score = n.train ? h('span', { class: 'score' }, evalSpan(n.train))
      : n.kind === 'gate' ? h('span', { class: 'score muted' },
        (n.attempts[0] && n.attempts[0].failures.join(', ')) || 'gate') : null;
    const dec = n.decision ? h('span', { class: 'muted why', title: n.decision.reason },
      n.decision.reason) : null;
    return h('button', {
      type: 'button', class: 'node' + (S.drawer && S.drawer.type === 'node' && S.drawer.run === run.id
        && S.drawer.id === n.id ? ' sel' : ''),
      'data-node': n.id, 'data-commit': n.commit || null, 'data-kind': n.kind,
      'data-round': n.rounds.length ? n.rounds.join(' ') : '0',
      title: n.message || n.summary || '',
      onclick: () => openNode(run.id, n.id),
    }, h('span', { class: 'rnd' }, n.rounds.length ? n.rounds.map((r) => 'r' + r).join(',') : 'r0'),
    h('span', { class: `badge k-${n.kind}` }, KIND[n.kind] || n.kind),
    h('code', { class: 'sha' }, n.commit ? n.commit.slice(0, 8) : 'no commit'),
    h('span', { class: 'subj' }, n.subject || n.summary || ''), score, dec);
  }
  function renderTree(run) {
    const body = $('#tree .body');
    body.textContent = '';
    const byId = new Map(run.nodes.map((n) => [n.id, n]));
    const kids = new Map();
    const roots = [];
    for (const n of run.nodes) {
      if (n.parent && byId.has(n.parent) && n.parent !== n.id) {
        if (!kids.has(n.parent)) kids.set(n.parent, []);
        kids.get(n.parent).push(n.id);
      } else roots.push(n.id);
    }
    const first = (id) => Math.min(...(byId.get(id).rounds.length ? byId.get(id).rounds : [0]));
    for (const v of kids.values()) v.sort((a, b) => first(a) - first(b) || (a < b ? -1 : 1));
    roots.sort((a, b) => (byId.get(a).kind === 'baseline' ? -1 : 0) - (byId.get(b).kind === 'baseline' ? -1 : 0) || first(a) - first(b));
    const seen = new Set();
    function chain(id, ul, main) {
      let cur = id;
      while (cur && !seen.has(cur)) {
        seen.add(cur);
        const ks = kids.get(cur) || [];
        const next = ks.find((k) => byId.get(k).kind === 'promoted' && !seen.has(k));
        const li = h('li', { class: main ? 'spine' : 'branch' }, nodeButton(run, byId.get(cur)));
        const side = ks.filter((k) => k !== next);
        if (side.length) {
          const sub = h('ul', {});
          for (const k of side) chain(k, sub, false);
          li.append(sub);
        }
        ul.append(li);
        cur = next;
      }
    }
    const ul = h('ul', { class: 'tree' });
    for (const r of roots) chain(r, ul, true);
    const counts = {};
    for (const n of run.nodes) counts[n.kind] = (counts[n.kind] || 0) + 1;
    put(body, h('p', { class: 'muted' }, Object.entries(counts).map(([k, v]) => `${v} ${KIND[k] || k}`)
      .join(' · ') + (run.harness_found ? '' : ` · harness repository not found at ${run.harness || '?'}: ` +
      'messages from the journal, no diffs')), ul);
  }

  // ------------------------------------------------------------------ outcome grid
  function gridColumns(run) {
    const cols = [];
    const lab = (c, w) => (c ? `${w}-${c.slice(0, 12)}` : null);
    // round 1's champion is the baseline: its own column only until round 1 has a challenger
    if (run.baseline && !run.rounds.length) cols.push({ t: 0, who: 'baseline', label: lab(run.baseline, 'train'), commit: run.baseline, head: 'base' });
    for (const rd of run.rounds) {
      cols.push({ t: rd.index, who: 'champion', label: lab(rd.champion, 'train'), commit: rd.champion, rd });
      cols.push({ t: rd.index, who: 'challenger', label: lab(rd.challenger, 'train'), commit: rd.challenger, rd });
    }
    return cols;
  }
  function liveCells(run) {
    const m = new Map();
    for (const v of run.live || []) m.set(v.label + '|' + v.case, v);
    return m;
  }
  function codeAt(run, label, i, live, key) {
    if (!label) return 'g';
    const c = (run.codes[label] || '')[i];
    if ((c === undefined || c === '.') && live.has(label + '|' + key)) return 'r';
    return c === undefined ? '.' : c;
  }
  function gridHtml(run, cols, cases, live) {
    let html = '<table class="grid"><thead><tr><th class="case">case</th>';
    for (let k = 0; k < cols.length; k++) {
      const c = cols[k];
      if (c.who === 'challenger') continue;
      if (c.who === 'baseline' || c.who === 'node') {
        html += `<th data-k="${k}" class="r-baseline" title="${esc(c.title || 'baseline ' + short(c.commit))}">${esc(c.head)}</th>`;
      } else {
        const rd = c.rd;
        const cls = 'r-' + (rd.pending ? 'pending' : rd.decision) + (S.hl && S.hl.run === run.id && S.hl.t === rd.index ? ' hl' : '');
        html += `<th colspan="2" class="${cls}" data-t="${rd.index}" title="${esc(`round ${rd.index}: ${rd.pending || rd.decision}${rd.summary ? ' · ' + rd.summary : ''}`)}">${rd.index}</th>`;
      }
    }
    html += '</tr></thead><tbody>';
    const sums = cols.map(() => 0);
    for (let i = 0; i < cases.length; i++) {
      const key = cases[i][0];
      html += `<tr><td class="case">${esc(key)}</td>`;
      for (let k = 0; k < cols.length; k++) {
        const c = cols[k];
        const code = codeAt(run, c.label, i, live, key);
        if (code === '1') sums[k] += 1;
        let extra = '';
        if (c.who === 'challenger') {
          extra = ' ch';
          const champ = codeAt(run, cols[k - 1].label, i, live, key);
          if (code === '1' && isFail(champ)) extra += ' gain';
          else if (champ === '1' && isFail(code)) extra += ' loss';
        }
        const cls = code === '.' ? 'sn' : code === 'g' ? 'sg' : 's' + code;
        const mark = extra.includes('gain') ? '▲' : extra.includes('loss') ? '▼' : '';
        html += `<td class="c ${cls}${extra}" data-k="${k}" data-i="${i}">${mark}</td>`;
      }
      html += '</tr>';
    }
    html += '<tr class="sum"><td class="case muted">successes</td>';
    for (let k = 0; k < cols.length; k++) html += `<td>${cols[k].label ? sums[k] : ''}</td>`;
    html += '</tr></tbody></table>';
    return html;
  }
  function bindGrid(wrap, run, cols, cases, live) {
    const cell = (ev) => {
      const td = ev.target.closest('td.c');
      return td ? { td, c: cols[+td.dataset.k], i: +td.dataset.i } : null;
    };
    wrap.addEventListener('click', (ev) => {
      const x = cell(ev);
      if (!x || !x.c.label) return;
      const code = codeAt(run, x.c.label, x.i, live, cases[x.i][0]);
      if (code === '.' || code === 'g') return;
      document.querySelectorAll('td.c.sel').forEach((e) => e.classList.remove('sel'));
      x.td.classList.add('sel');
      openRollout(run.id, x.c.label, cases[x.i][0]);
    });
    wrap.addEventListener('mousemove', (ev) => {
      const x = cell(ev);
      if (!x) { hideTip(); return; }
      const code = codeAt(run, x.c.label, x.i, live, cases[x.i][0]);
      const where = x.c.who === 'baseline' ? 'baseline' : x.c.who === 'node' ? x.c.title
        : `round ${x.c.t} ${x.c.who}`;
      let flip = '';
      if (x.td.classList.contains('gain')) flip = '\nflip: the challenger succeeds where the champion failed';
      if (x.td.classList.contains('loss')) flip = '\nflip: the challenger fails where the champion succeeded';
      showTip(`${cases[x.i][0]} · ${where} ${short(x.c.commit)}\n${OUTCOME[code] || code}${flip}`, ev);
    });
    wrap.addEventListener('mouseleave', hideTip);
  }
  function gridKey() {
    const sw = (cls, text) => h('span', {}, h('span', { class: 'sw', style: cls }), text);
    return h('div', { class: 'key' }, sw('background:var(--ok)', 'success'),
      sw('background:var(--fail)', 'failure'), sw('background:var(--fail2)', 'turn/time limit'),
      sw('background:var(--infra)', 'infrastructure error'), sw('background:var(--none)', 'not run'),
      sw('background:repeating-linear-gradient(45deg,#e3e6ea 0 3px,#fff 3px 6px)', 'no challenger (gate)'),
      h('span', {}, h('b', { class: 'ok' }, '▲ '), 'flip to success'),
      h('span', {}, h('b', { class: 'bad' }, '▼ '), 'flip to failure (challenger vs champion, same case)'),
      h('span', {}, 'each round: champion | challenger; click a cell for the rollout'));
  }
  function renderGrid(run) {
    const body = $('#grid .body');
    body.textContent = '';
    const cases = run.cases.train || [];
    if (!cases.length) { body.append(h('p', { class: 'muted' }, 'no rollouts yet')); return; }
    const cols = gridColumns(run);
    const live = liveCells(run);
    const wrap = h('div', { class: 'grid-wrap' });
    wrap.innerHTML = gridHtml(run, cols, cases, live);  // markup built with esc() only
    bindGrid(wrap, run, cols, cases, live);
    let gains = 0, losses = 0;
    wrap.querySelectorAll('td.gain').forEach(() => gains++);
    wrap.querySelectorAll('td.loss').forEach(() => losses++);
    body.append(gridKey(), wrap, h('p', { class: 'muted' },
      `${cases.length} cases × ${run.rounds.length} rounds; ${gains} flips to success and ${losses} to failure ` +
      'between champion and challenger.'));
    if (S.hl && S.hl.run === run.id) {
      const th = wrap.querySelector(`th[data-t="${S.hl.t}"]`);
      if (th) th.scrollIntoView({ block: 'nearest', inline: 'center' });
    }
  }

  // ------------------------------------------------------------------ held-out
  function renderHeldout(run) {
    const sec = $('#heldout');
    const body = $('.body', sec);
    body.textContent = '';
    const hs = run.heldout || [];
    sec.classList.toggle('empty', !hs.length);
    if (!hs.length) return;
    const bar = (e) => {
      if (!e || !e.n_run) return null;
      const lo = e.ci95 ? e.ci95[0] : rate(e), hi = e.ci95 ? e.ci95[1] : rate(e);
      return s('svg', { width: 160, height: 12, viewBox: '0 0 160 12' },
        s('rect', { x: 0, y: 5, width: 160, height: 2, fill: '#e6e9ee' }),
        s('rect', { x: 160 * lo, y: 3, width: Math.max(2, 160 * (hi - lo)), height: 6, fill: '#9fb7d6' }),
        s('rect', { x: 160 * rate(e) - 1.5, y: 0, width: 3, height: 12, fill: '#2f6fb3' }));
    };
    const byCommit = new Map(run.nodes.map((n) => [n.commit, n]));
    body.append(h('table', { class: 't' },
      h('thead', {}, h('tr', {}, ['node', 'commit', 'change', 'held-out', '', 'training'].map((x) => h('th', {}, x)))),
      h('tbody', {}, hs.map((x) => {
        const n = byCommit.get(x.commit);
        return h('tr', { 'data-commit': x.commit },
          h('td', {}, x.node),
          h('td', {}, h('button', { type: 'button', class: 'node', style: 'padding:0',
            onclick: () => n && openNode(run.id, n.id) }, h('code', {}, short(x.commit, 8)))),
          h('td', {}, n ? n.subject : ''), h('td', {}, evalSpan(x)), h('td', {}, bar(x)),
          h('td', {}, evalSpan(n && n.train)));
      }))));
    const cases = run.cases.heldout || [];
    if (cases.length) {
      const cols = hs.filter((x) => x.label).map((x) => ({ who: 'node', label: x.label, commit: x.commit,
        head: x.node === 'final champion' ? 'champ' : x.node.split(' ')[0], title: `${x.node} ${short(x.commit)}` }));
      const live = liveCells(run);
      const wrap = h('div', { class: 'grid-wrap wide', style: 'margin-top:10px' });
      wrap.innerHTML = gridHtml(run, cols, cases, live);
      bindGrid(wrap, run, cols, cases, live);
      body.append(wrap);
    }
  }

  // ------------------------------------------------------------------ cost
  function renderCost(run) {
    const body = $('#cost .body');
    body.textContent = '';
    const c = run.cost;
    const kv = (pairs) => h('dl', { class: 'kv' }, pairs.map(([k, v]) => [h('dt', {}, k), h('dd', {}, v)]));
    body.append(kv([
      ['cost', `${money(c.total_usd)} (task agent ${money(c.agent_usd)}, optimizer ${money(c.optimizer_usd)})`],
      ['tokens', `${c.agent_tokens.toLocaleString()} task agent, ${c.optimizer_tokens.toLocaleString()} optimizer`],
      ['rollouts', `${c.rollouts_run} run (${c.rollouts_retried} retried, ${c.infra_errors} infrastructure errors), ` +
        `${c.rollouts_cached} from the cache, ${c.rollouts_saved} saved by early stopping`],
      ['time', `${secs(c.rollout_s)} of rollouts; ${secs(c.campaign_s)} from the first journal record to the last`],
      ['proposals', `${c.proposals} (${c.gate_rejections} rejected by the gate)`],
    ]));
    const rows = run.rounds.map((rd) => {
      const e = rd.challenger_eval;
      return h('tr', { 'data-round': rd.index },
        h('td', { class: 'num' }, rd.index),
        h('td', {}, h('span', { class: `badge k-${rd.pending ? 'pending' : rd.decision}` }, rd.pending || rd.decision)),
        h('td', { class: 'num' }, rd.attempts ?? '—'),
        h('td', { class: 'num' }, e ? e.n_run : '—'), h('td', { class: 'num' }, e ? e.saved || (e.n - e.n_run) || 0 : '—'),
        h('td', { class: 'num' }, e ? money(e.cost_usd) : '—'),
        h('td', { class: 'num' }, secs(rd.timings && rd.timings.total_s)),
        h('td', { class: 'muted' }, rd.reason));
    });
    if (rows.length) {
      body.append(h('table', { class: 't' }, h('thead', {}, h('tr', {},
        ['round', 'decision', 'gate attempts', 'challenger rollouts', 'saved', 'challenger cost', 'round time', 'reason']
          .map((x, k) => h('th', { class: k !== 1 && k !== 7 ? 'num' : null }, x)))), h('tbody', {}, rows)));
    }
  }

  // ------------------------------------------------------------------ live views
  function renderLive(run) {
    const sec = $('#live');
    const body = $('.body', sec);
    body.textContent = '';
    const views = run.live || [];
    sec.classList.toggle('empty', !views.length);
    if (!views.length) return;
    body.append(h('ul', {}, views.map((v) => {
      const url = safeUrl(v.url);
      return h('li', { class: 'live-view', 'data-case': v.case, 'data-label': v.label },
        h('span', { class: 'live-dot' }), `${v.case} [${v.label}] `,
        url ? h('a', { href: url, target: '_blank', rel: 'noopener noreferrer' }, 'watch the live view')
          : h('span', { class: 'muted' }, 'no link'),
        h('span', { class: 'muted' }, ` worker ${v.pid}`));
    })));
  }

  // ------------------------------------------------------------------ drawer: node
  function openDrawer(title) {
    const d = $('#drawer');
    d.hidden = false;
    document.body.classList.add('drawer-open');
    $('#drawer-title').textContent = title;
    const b = $('#drawer-body');
    b.textContent = '';
    b.scrollTop = 0;
    return b;
  }
  function closeDrawer() {
    $('#drawer').hidden = true;
    document.body.classList.remove('drawer-open');
    S.drawer = null;
    setHash();
    document.querySelectorAll('.node.sel').forEach((e) => e.classList.remove('sel'));
  }
  function kvList(pairs) {
    return h('dl', { class: 'kv' }, pairs.filter((p) => p && p[1] !== null && p[1] !== undefined && p[1] !== '')
      .map(([k, v]) => [h('dt', {}, k), h('dd', {}, v)]));
  }
  function renderDiff(p) {
    const frag = [];
    if (p.error) return h('p', { class: 'err-note' }, p.error);
    if (p.files && p.files.length) {
      frag.push(h('table', { class: 't' }, h('tbody', {}, p.files.map((f) => h('tr', {},
        h('td', {}, h('code', {}, f.path)), h('td', { class: 'num ok' }, '+' + f.added),
        h('td', { class: 'num bad' }, '−' + f.removed))))));
    } else frag.push(h('p', { class: 'muted' }, 'no changes'));
    const pre = h('pre', { class: 'box diff' });
    for (const line of (p.diff || '').split('\n')) {
      const cls = line.startsWith('diff --git') ? 'file' : line.startsWith('@@') ? 'hunk'
        : line.startsWith('+') && !line.startsWith('+++') ? 'add'
          : line.startsWith('-') && !line.startsWith('---') ? 'del' : null;
      pre.append(cls ? h('span', { class: cls }, line) : document.createTextNode(line + '\n'));
    }
    frag.push(pre);
    if (p.diff_cut_bytes) frag.push(h('p', { class: 'muted' }, `diff cut: ${p.diff_cut_bytes} more bytes`));
    return frag;
  }
  function openNode(runId, id) {
    const run = DATA.runs[runId];
    const n = run && run.nodes.find((x) => x.id === id || x.commit === id);
    if (!n) return;
    S.drawer = { type: 'node', run: runId, id: n.id };
    setHash();
    document.querySelectorAll('.node.sel').forEach((e) => e.classList.remove('sel'));
    document.querySelectorAll(`#tree .node[data-node="${CSS.escape(n.id)}"]`).forEach((e) => e.classList.add('sel'));
    const b = openDrawer(`${KIND[n.kind] || n.kind} ${n.commit ? short(n.commit, 8) : ''} ${n.subject || ''}`);
    b.dataset.view = 'node';
    b.dataset.node = n.id;
    const parent = n.parent ? run.nodes.find((x) => x.id === n.parent) : null;
    put(b, kvList([
      ['campaign', run.name],
      ['kind', h('span', { class: `badge k-${n.kind}` }, KIND[n.kind] || n.kind)],
      ['commit', n.commit ? h('code', {}, n.commit) : 'none (the attempt made no commit)'],
      ['round', n.rounds.length ? n.rounds.join(', ') : '0 (baseline)'],
      ['parent', parent ? h('button', { type: 'button', class: 'node', style: 'padding:0',
        onclick: () => openNode(runId, parent.id) }, h('code', {}, short(parent.commit, 8)), ' ',
      parent.subject || KIND[parent.kind]) : null],
      ['author', n.author ? `${n.author}${n.time ? ', ' + new Date(n.time * 1000).toLocaleString() : ''}` : null],
    ]));
    if (n.decision) {
      const st = Object.entries(n.decision.statistic || {});
      put(b, h('h3', {}, 'Decision'), h('p', {}, h('b', { class: n.decision.promote ? 'ok' : 'bad' },
        n.decision.promote ? 'promoted' : 'kept the champion'), ` in round ${n.decision.round}: `, n.decision.reason),
      st.length ? kvList(st.map(([k, v]) => [k, typeof v === 'number' ? String(+v.toFixed(6)) : JSON.stringify(v)])) : null);
    }
    if (n.train) {
      put(b, h('h3', {}, 'Training'), h('p', {}, evalSpan(n.train),
        n.train.stop ? h('span', { class: 'muted' }, ` · stopped: ${n.train.stop}`) : null,
        n.train.infra_errors ? h('span', { class: 'bad' }, ` · ${n.train.infra_errors} infrastructure errors`) : null,
        ' ', n.rounds.length ? h('button', { type: 'button', onclick: () => {
          S.hl = { run: runId, t: n.rounds[n.rounds.length - 1] }; renderGrid(run);
          $('#grid').scrollIntoView({ block: 'start' });
        } }, 'show its rollouts') : null));
      const rd = run.rounds.find((r) => r.challenger === n.commit);
      if (rd && rd.champion_eval) put(b, h('p', { class: 'muted' }, `champion then: ${short(rd.champion, 8)} `, evalSpan(rd.champion_eval)));
    }
    if (n.heldout && n.heldout.length) {
      put(b, h('h3', {}, 'Held-out'), n.heldout.map((x) => h('p', {}, `${x.node}: `, evalSpan(x))));
    }
    for (const a of n.attempts || []) {
      put(b, h('h3', {}, `Gate, round ${a.round} attempt ${a.attempt ?? '?'}: `,
        h('span', { class: a.passed ? 'ok' : 'bad' }, a.passed ? 'passed' : 'rejected')),
      a.failures.length ? h('p', {}, a.failures.map((f) => h('span', { class: 'chip bad' }, f))) : null,
      a.reasons.length ? h('ul', {}, a.reasons.map((r) => h('li', {}, r))) : null,
      a.changed_paths.length ? h('p', { class: 'muted' }, 'changed: ', a.changed_paths.map((p) => h('code', { class: 'chip' }, p))) : null,
      a.error ? h('pre', { class: 'box bad' }, a.error) : null,
      a.proposal ? h('details', {}, h('summary', {}, 'optimizer\'s message'), h('pre', { class: 'box' }, a.proposal)) : null,
      a.tests_output ? h('details', {}, h('summary', {}, 'harness tests output'), h('pre', { class: 'box' }, a.tests_output)) : null);
    }
    if (n.message) put(b, h('h3', {}, 'Commit message'), h('pre', { class: 'box msg' }, n.message));
    if (n.commit) {
      const slot = h('div', { class: 'diff-slot' }, h('p', { class: 'muted' }, 'loading the diff…'));
      put(b, h('h3', {}, parent || n.git_parent ? `Diff against its parent ${short(n.git_parent, 8)}` : 'Files'), slot);
      load(`commit:${runId}:${n.commit}`, fill(run.urls.commit, { sha: n.commit })).then((p) => {
        slot.textContent = '';
        put(slot, renderDiff(p));
        slot.dataset.loaded = '1';
      }, () => { slot.textContent = 'no diff available (the harness repository was not found when the report was written)'; });
    }
  }

  // ------------------------------------------------------------------ drawer: rollout
  function slugOf(run, label, key) {
    const set = (run.evals[label] && run.evals[label].set) || label.split('-')[0];
    const hit = (run.cases[set] || []).find((c) => c[0] === key);
    if (hit) return hit[1];
    const i = key.lastIndexOf(':');
    return key.slice(0, i).replace(/\//g, '__') + '__' + key.slice(i + 1);
  }
  function frameFig(p, f, k, cls) {
    const img = h('img', { class: 'frame ' + cls, src: cls === 'final' ? f.full : f.thumb, alt: `frame ${k}`,
      loading: cls === 'inline' ? 'lazy' : null, 'data-frame': k,
      onclick: () => showBox(p.frames, k) });
    return h('figure', {}, img, h('figcaption', {}, cls === 'final' ? `#${k} of ${p.frames.length}` : `#${k}` +
      (f.event !== null && p.timeline[f.event] ? ` · ${Number(p.timeline[f.event].t).toFixed(1)} s` : '')));
  }
  function renderRollout(b, run, p) {
    const sigs = p.signatures || [];
    put(b, h('p', {}, h('span', { class: 'badge', style: `background:var(--${p.success ? 'ok' : 'fail'})` },
      p.success ? 'success' : 'failure'), ' ', h('code', {}, p.exit_reason || '?'), ' ',
    sigs.map((x) => h('span', { class: 'chip ' + (x === 'success' ? 'ok' : 'bad'), title: DATA.signatures[x] || '' }, x)),
    p.signatures === null ? h('span', { class: 'muted' }, 'no failure signature (a record of another hevo version)') : null));
    const ev = run.evals[p.label];
    const node = run.nodes.find((n) => n.commit === p.harness_commit);
    put(b, kvList([
      ['case', h('code', {}, p.case)],
      ['evaluation', `${p.label}${ev ? ' (' + evalText(ev) + ')' : ''}`],
      ['harness', node ? h('button', { type: 'button', class: 'node', style: 'padding:0',
        onclick: () => openNode(run.id, node.id) }, h('code', {}, short(p.harness_commit, 8)), ' ', node.subject)
        : h('code', {}, short(p.harness_commit, 12))],
      ['agent', p.agent],
      ['work', `${p.tool_calls ?? '?'} tool calls, ${p.turns ?? '?'} turns, ${secs(p.wall_s)}, ${p.tokens} tokens` +
        (p.cost_usd ? `, ${money(p.cost_usd)}` : '') + (p.attempts > 1 ? `, ${p.attempts} attempts` : '') +
        (p.cached ? ', from the cache' : '')],
      ['instruction', p.instruction],
    ]));
    if (sigs.length && sigs[0] !== 'success') {
      put(b, h('ul', { class: 'muted' }, sigs.map((x) => h('li', {}, h('code', {}, x), ': ', DATA.signatures[x] || ''))));
    }
    if (p.error) put(b, h('h3', {}, 'Error'), h('pre', { class: 'box' }, p.error));
    if (p.frames.length) {
      const last = p.frames[p.final_frame];
      const at = last.event !== null && p.timeline[last.event] ? ` (at ${Number(p.timeline[last.event].t).toFixed(1)} s)` : '';
      put(b, h('h3', {}, `Final frame: the last one kept${at}`), h('div', { class: 'frames final-frame' },
        frameFig(p, p.frames[p.final_frame], p.final_frame, 'final')));
      if (p.frames.length > 1) {
        put(b, h('h3', {}, `Frames the agent saw (${p.frames.length})`),
          h('div', { class: 'frames strip' }, p.frames.map((f, k) => frameFig(p, f, k, 'thumb'))));
      }
    } else put(b, h('p', { class: 'muted' }, 'no frames were kept for this rollout'));
    put(b, h('h3', {}, `Timeline (${p.timeline.length} events)`));
    const ol = h('ol', { class: 'timeline' });
    for (const e of p.timeline) {
      const head = h('div', { class: 'th' }, h('span', { class: 'tt' }, e.t === null || e.t === undefined ? '' : Number(e.t).toFixed(2) + ' s'),
        h('span', { class: 'kind' }, e.kind === 'feedback' ? 'controller' : String(e.kind).replace('_', ' ')),
        e.name ? h('b', {}, e.name) : null,
        e.arguments ? h('code', {}, JSON.stringify(e.arguments)) : null,
        e.is_error ? h('span', { class: 'bad' }, 'error') : null);
      const li = h('li', { class: String(e.kind) + (e.is_error ? ' err' : '') }, head);
      if (e.text) li.append(h('pre', {}, e.text));
      if (e.data !== null && e.data !== undefined) {
        const txt = typeof e.data === 'string' ? e.data : JSON.stringify(e.data, null, 1);
        if (e.kind === 'feedback') li.append(h('pre', {}, typeof e.data === 'string' ? e.data : JSON.stringify(e.data)));
        else li.append(h('details', {}, h('summary', {}, 'data'), h('pre', {}, txt)));
      }
      if (e.images && e.images.length) li.append(h('div', { class: 'frames' }, e.images.map((k) => frameFig(p, p.frames[k], k, 'inline'))));
      ol.append(li);
    }
    put(b, ol);
    const cut = Object.entries(p.truncated || {});
    if (cut.length || p.cut_chars) {
      put(b, h('p', { class: 'muted' }, 'cut to stay within bounds: ' +
        cut.map(([k, v]) => `${k} ${v}`).concat(p.cut_chars ? [`${p.cut_chars} characters in this page`] : []).join(', ')));
    }
  }
  function openRollout(runId, label, key) {
    const run = DATA.runs[runId];
    if (!run) return;
    S.drawer = { type: 'rollout', run: runId, label, case: key };
    setHash();
    const b = openDrawer(`${key} · ${label}`);
    b.dataset.view = 'rollout';
    b.dataset.label = label;
    b.dataset.case = key;
    const slug = slugOf(run, label, key);
    const view = (run.live || []).find((v) => v.label === label && v.case === key);
    const note = h('p', { class: 'muted' }, 'loading…');
    b.append(note);
    load(`rollout:${runId}:${label}:${slug}`, fill(run.urls.rollout, { label, slug })).then((p) => {
      if (!S.drawer || S.drawer.label !== label || S.drawer.case !== key) return;
      if (!p) throw new Error('no record yet');
      note.remove();
      renderRollout(b, run, p);
      b.dataset.loaded = '1';
    }).catch(() => {
      note.textContent = view ? 'running now; ' : 'no record of this rollout yet';
      const url = view && safeUrl(view.url);
      if (url) note.append(h('a', { href: url, target: '_blank', rel: 'noopener noreferrer' }, 'watch its live view'));
      b.dataset.loaded = 'none';
    });
  }

  // ------------------------------------------------------------------ lightbox
  function showBox(frames, k) {
    S.box = { frames, k };
    const lb = $('#lightbox');
    const f = frames[k];
    $('img', lb).src = f.full;
    $('figcaption', lb).textContent = `frame ${k + 1} of ${frames.length} · ${f.path} · ← → to step, Esc to close`;
    lb.hidden = false;
  }
  $('#lightbox').addEventListener('click', () => { $('#lightbox').hidden = true; S.box = null; });
  document.addEventListener('keydown', (ev) => {
    if (S.box) {
      if (ev.key === 'Escape') { $('#lightbox').hidden = true; S.box = null; }
      if (ev.key === 'ArrowRight' && S.box.k + 1 < S.box.frames.length) showBox(S.box.frames, S.box.k + 1);
      if (ev.key === 'ArrowLeft' && S.box.k > 0) showBox(S.box.frames, S.box.k - 1);
    } else if (ev.key === 'Escape' && S.drawer) closeDrawer();
  });
  $('#drawer-close').addEventListener('click', closeDrawer);

  // ------------------------------------------------------------------ routing and rendering
  function setHash() {
    const d = S.drawer;
    let hash = '';
    if (d && d.type === 'node') hash = `#run=${d.run}&node=${encodeURIComponent(d.id)}`;
    else if (d && d.type === 'rollout') hash = `#run=${d.run}&rollout=${encodeURIComponent(d.label)}&case=${encodeURIComponent(d.case)}`;
    else if (DATA.runs.length > 1) hash = `#run=${S.run}`;
    try { history.replaceState(null, '', hash || location.pathname + location.search); } catch (e) { /* file:// */ }
  }
  function fromHash() {
    const q = new URLSearchParams(location.hash.slice(1));
    const r = +(q.get('run') || 0);
    if (DATA.runs[r]) S.run = r;
    if (q.get('node')) openNode(S.run, q.get('node'));
    else if (q.get('rollout') && q.get('case')) openRollout(S.run, q.get('rollout'), q.get('case'));
  }
  // the sections below the fold (the grid is most of the page's DOM) render after the first
  // frame, so the summary, plot and lineage show at once
  const later = (f) => requestAnimationFrame(() => setTimeout(f, 0));
  function renderRun(then) {
    const run = DATA.runs[S.run] || DATA.runs[0];
    if (!run) return;
    renderLive(run);
    renderTree(run);
    const rest = () => {
      renderGrid(run);
      renderHeldout(run);
      renderCost(run);
      if (then) then();
    };
    if (then) later(rest); else rest();
  }
  function renderAll(then) {
    const n = DATA.runs.length;
    $('#meta').textContent = `${n} campaign${n === 1 ? '' : 's'} · ${DATA.mode === 'serve' ? 'live, read-only' : 'written'} ${DATA.generated}`;
    if (!DATA.runs[S.run]) S.run = 0;
    renderSummary();
    renderPlot();
    renderTabs();
    renderRun(() => {
      document.body.dataset.version = DATA.version || '';
      document.body.dataset.rounds = DATA.runs.map((r) => r.rounds.filter((x) => !x.pending).length).join(',');
      then();
    });
  }
  function refreshDrawer(old) {
    const d = S.drawer;
    if (!d) return;
    if (d.type === 'node') openNode(d.run, d.id);
    else if (d.type === 'rollout' && $('#drawer-body').dataset.loaded !== '1') {
      cache.delete(`rollout:${d.run}:${d.label}:${slugOf(DATA.runs[d.run], d.label, d.case)}`);
      openRollout(d.run, d.label, d.case);
    }
  }

  const ready = () => {
    document.body.dataset.readyMs = String(Math.round(performance.now()));
    document.body.dataset.ready = '1';
  };
  if (!DATA.runs.length) {
    $('#main').textContent = 'no runs';
    ready();
  } else {
    renderAll(() => { fromHash(); ready(); });
  }

  // ------------------------------------------------------------------ hevo serve: live updates
  if (DATA.mode === 'serve') {
    const status = $('#live-status');
    let busy = false;
    const poll = async () => {
      if (busy) return;
      busy = true;
      try {
        const v = await (await fetch('api/version', { cache: 'no-store' })).json();
        if (v.version !== DATA.version) {
          const next = await (await fetch('api/state', { cache: 'no-store' })).json();
          const old = DATA;
          DATA = next;
          for (const k of [...cache.keys()]) if (k.startsWith('rollout:')) cache.delete(k);
          await new Promise((done) => renderAll(done));
          refreshDrawer(old);
        }
        status.textContent = '';
        status.append(h('span', { class: 'live-dot' }), `live · updated ${new Date().toLocaleTimeString()}`);
      } catch (e) {
        status.textContent = '';
        status.append(h('span', { class: 'live-dot off' }), 'server unreachable; retrying');
      } finally {
        busy = false;
      }
    };
    setInterval(poll, DATA.poll_ms || 1000);
  }
})();
