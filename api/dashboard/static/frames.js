// The episode page's frame stepping: one kept frame at a time (earlier / later, arrow keys), following the step
// slider when it moves. Without this script the frames are shown side by side.
(function () {
  const frames = Array.from(document.querySelectorAll('#frame-strip .frame'));
  const stepper = document.getElementById('frame-stepper');
  const out = document.getElementById('frame-readout');
  let i = frames.length - 1;
  function show(k) {
    i = Math.max(0, Math.min(frames.length - 1, k));
    frames.forEach((f, j) => { f.hidden = j !== i; });
    out.textContent = `frame ${i + 1} of ${frames.length} (step ${frames[i].dataset.step})`;
  }
  stepper.hidden = false;
  document.getElementById('frame-prev').addEventListener('click', () => show(i - 1));
  document.getElementById('frame-next').addEventListener('click', () => show(i + 1));
  stepper.addEventListener('keydown', (e) => {
    if (e.key === 'ArrowLeft') show(i - 1);
    if (e.key === 'ArrowRight') show(i + 1);
  });
  const slider = document.getElementById('step-slider');
  if (slider) {
    slider.addEventListener('input', () => {  // the last frame seen at or before the slider's step
      const step = Number(slider.value);
      let k = 0;
      frames.forEach((f, j) => { if (Number(f.dataset.step) <= step) k = j; });
      show(k);
    });
  }
  show(i);
})();
