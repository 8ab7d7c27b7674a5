// Calling a participant whose turn has come: a chime (Web Audio, no file to load) and, when the tab is
// hidden, a system notification.

let audio: AudioContext | null = null;

/** Browsers only let pages play sound after a gesture: call this from the "Join" click. */
export function primeSound(): void {
  try {
    audio ??= new AudioContext();
    void audio.resume();
  } catch {
    audio = null;
  }
}

export function chime(): void {
  if (!audio) return;
  const now = audio.currentTime;
  for (const [i, freq] of [660, 880, 990].entries()) {
    const osc = audio.createOscillator();
    const gain = audio.createGain();
    osc.frequency.value = freq;
    gain.gain.setValueAtTime(0.0001, now + i * 0.18);
    gain.gain.exponentialRampToValueAtTime(0.25, now + i * 0.18 + 0.02);
    gain.gain.exponentialRampToValueAtTime(0.0001, now + i * 0.18 + 0.3);
    osc.connect(gain).connect(audio.destination);
    osc.start(now + i * 0.18);
    osc.stop(now + i * 0.18 + 0.32);
  }
}

export function askNotificationPermission(): void {
  if ("Notification" in window && Notification.permission === "default") {
    Notification.requestPermission().catch(() => undefined);
  }
}

export function notifyTurn(studyName: string): void {
  chime();
  if (document.hidden && "Notification" in window && Notification.permission === "granted") {
    new Notification("CrowdGrasp: it's your turn", { body: `${studyName}: the robot is ready for you.` });
  }
}
