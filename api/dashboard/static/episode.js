// The episode page's step slider: moves the robot marker along the stored trajectory.
(function () {
  const data = JSON.parse(document.getElementById('steps-data').textContent);
  const slider = document.getElementById('step-slider');
  const robot = document.getElementById('robot');
  const out = document.getElementById('step-readout');
  const last = data.steps.length - 1;
  function show(i) {
    const [u, v, heading, action, collided] = data.steps[i];
    robot.setAttribute('transform', `translate(${u} ${v}) rotate(${heading})`);
    const name = action >= 0 ? data.actions[action] : 'start';
    out.textContent = `step ${i} of ${last}: ${name}${collided ? ' (collision)' : ''}`;
  }
  slider.addEventListener('input', () => show(Number(slider.value)));
  show(Number(slider.value));
})();
