// The episode table: filtered and paged in the browser, so the page stays fast with thousands of
// episodes (only one page of rows, and its images, exist at a time).
(function () {
  "use strict";
  var PAGE = 50;
  var rows = window.TREAD_EPISODES || [];
  var byId = function (id) { return document.getElementById(id); };
  var task = byId("f-task"), status = byId("f-status"), text = byId("f-text");
  var body = document.querySelector("#episodes tbody");
  var page = 0, shown = rows;
  Array.from(new Set(rows.map(function (r) { return r.task; }))).sort().forEach(function (t) {
    var o = document.createElement("option"); o.value = t; o.textContent = t || "(no task)"; task.appendChild(o);
  });
  function num(x, d) { return x === null || x === undefined ? "-" : x.toFixed(d); }
  function cell(tr, content) { var td = document.createElement("td"); if (content instanceof Node) td.appendChild(content); else td.textContent = content; tr.appendChild(td); return td; }
  function render() {
    var pages = Math.max(1, Math.ceil(shown.length / PAGE));
    page = Math.min(page, pages - 1);
    body.textContent = "";
    shown.slice(page * PAGE, (page + 1) * PAGE).forEach(function (r) {
      var tr = document.createElement("tr");
      var a = document.createElement("a"); a.href = r.href;
      if (r.img) { var img = document.createElement("img"); img.className = "thumb"; img.loading = "lazy"; img.src = r.img; img.alt = "episode " + r.i; a.appendChild(img); }
      else a.textContent = "(no frames)";
      cell(tr, a);
      var link = document.createElement("a"); link.href = r.href; link.textContent = r.i; cell(tr, link);
      cell(tr, r.task);
      cell(tr, r.status + (r.stage ? " (" + r.stage + ")" : "")).className = "status-" + r.status;
      cell(tr, r.n); cell(tr, num(r.err, 3)); cell(tr, num(r.iou, 3)); cell(tr, r.rep);
      body.appendChild(tr);
    });
    byId("f-count").textContent = shown.length + " of " + rows.length + " episodes";
    byId("p-at").textContent = "page " + (page + 1) + " / " + pages;
    byId("p-prev").disabled = page === 0; byId("p-next").disabled = page >= pages - 1;
  }
  function filter() {
    var t = task.value, s = status.value, words = text.value.toLowerCase().split(/\s+/).filter(Boolean);
    shown = rows.filter(function (r) {
      if (t && r.task !== t) return false;
      if (s && r.status !== s) return false;
      var hay = (r.i + " " + r.task).toLowerCase();
      return words.every(function (w) { return hay.indexOf(w) >= 0; });
    });
    page = 0; render();
  }
  task.addEventListener("change", filter); status.addEventListener("change", filter); text.addEventListener("input", filter);
  byId("p-prev").addEventListener("click", function () { page -= 1; render(); });
  byId("p-next").addEventListener("click", function () { page += 1; render(); });
  render();
})();
