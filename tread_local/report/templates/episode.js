// One click on a still plays its segment's preview in the one player of the page.
(function () {
  "use strict";
  var video = document.getElementById("preview"), label = document.getElementById("player-label");
  document.querySelectorAll("img.still[data-preview]").forEach(function (img) {
    img.addEventListener("click", function () {
      video.poster = img.src;
      video.src = img.dataset.preview;
      label.textContent = "";
      var b = document.createElement("b");
      b.textContent = img.alt ? (Number(img.dataset.k) + 1) + ". " + img.alt : "";
      label.appendChild(b);
      video.play().catch(function () {});  // a browser may refuse autoplay; the controls still work
      document.querySelectorAll("img.still.playing").forEach(function (x) { x.classList.remove("playing"); });
      img.classList.add("playing");
    });
  });
})();
