// The dashboard's entry: the API key field (session storage), and the pages by URL fragment
// (#/ the job list, #/new a new job, #/jobs/{id} a job), so no dashboard path shadows an API route.
import { apiKey, setApiKey } from "./api.js";
import { renderJob } from "./jobpage.js";
import { renderList } from "./list.js";
import { renderNewJob } from "./newjob.js";
import "./style.css";
import { clearProblems } from "./ui.js";

const app = document.getElementById("app");
let stop = null;

function navigate(hash) {
  if (location.hash === hash) route();
  else location.hash = hash;
}

function route() {
  if (stop) stop();
  stop = null;
  const hash = location.hash || "#/";
  const job = /^#\/jobs\/([^/?]+)/.exec(hash);
  for (const a of document.querySelectorAll("[data-nav]")) a.classList.remove("active");
  if (job) {
    stop = renderJob(app, decodeURIComponent(job[1]), navigate);
  } else if (hash.startsWith("#/new")) {
    document.querySelector('[data-nav="new"]').classList.add("active");
    renderNewJob(app, navigate);
  } else {
    document.querySelector('[data-nav="list"]').classList.add("active");
    stop = renderList(app);
  }
}

const keyInput = document.getElementById("api-key");
const keyState = document.getElementById("key-state");
const showKeyState = () => {
  keyState.textContent = apiKey() ? "key set for this tab" : "no key";
};
keyInput.value = apiKey();
showKeyState();
document.getElementById("key-form").addEventListener("submit", (e) => {
  e.preventDefault();
  setApiKey(keyInput.value.trim());
  showKeyState();
  clearProblems();
  route();
});

window.addEventListener("hashchange", route);
route();
