// New job: a scene dropped (folder or archive) or picked, the parameters form generated from
// GET /options (defaults, limits, descriptions), the server's checks run here first, then the upload
// with its progress, file by file, resuming an interrupted upload of the same scene.
import { getJson } from "./api.js";
import { ARCHIVE, SceneProblem, archiveEntries, checkScene, droppedEntries, isPhotoScene, sceneFiles } from "./scene.js";
import { el, formatBytes, progressBar, showProblem } from "./ui.js";
import { submitArchive, submitFiles } from "./upload.js";

function schemaOf(prop, defs) {
  if (prop.$ref) return defs[prop.$ref.split("/").pop()];
  return prop;
}

/** One input per parameter of the JSON schema; returns {node, read()} where read() gives the params
 * that differ from the defaults (throws SceneProblem for a value outside its limits). */
function paramsForm(options) {
  const schema = options.params_schema;
  const defs = schema.$defs || {};
  const fields = [];
  const node = el("fieldset.params", {}, el("legend", { text: "Parameters" }));
  for (const [name, raw] of Object.entries(schema.properties)) {
    const prop = schemaOf(raw, defs);
    const def = options.defaults[name];
    const id = `param-${name}`;
    let input;
    let read;
    const variants = prop.anyOf ? prop.anyOf.map((p) => schemaOf(p, defs)) : [prop];
    const main = variants.find((v) => v.type !== "null") || prop;
    const nullable = variants.some((v) => v.type === "null");
    let limits = "";
    if (main.enum) {
      input = el("select", { id, name }, main.enum.map((v) => el("option", { value: v, text: v })));
      input.value = def;
      read = () => input.value;
    } else if (main.type === "boolean") {
      input = el("input", { id, name, type: "checkbox", checked: def === true });
      read = () => input.checked;
    } else if (main.type === "integer" || main.type === "number") {
      input = el("input", { id, name, type: "number", step: main.type === "integer" ? 1 : "any", min: main.minimum, max: main.maximum, value: def ?? "" });
      limits = `${main.minimum ?? "−∞"} … ${main.maximum ?? "∞"}`;
      read = () => {
        if (input.value === "" && nullable) return null;
        const v = Number(input.value);
        if (!Number.isFinite(v) || (main.type === "integer" && !Number.isInteger(v))) throw new SceneProblem(`${name}: ${JSON.stringify(input.value)} is not ${main.type === "integer" ? "an integer" : "a number"}`);
        if (main.minimum !== undefined && v < main.minimum) throw new SceneProblem(`${name}: ${v} is below the minimum ${main.minimum}`);
        if (main.maximum !== undefined && v > main.maximum) throw new SceneProblem(`${name}: ${v} is above the maximum ${main.maximum}`);
        return v;
      };
    } else if (main.type === "array") {
      input = el("input", { id, name, type: "text", placeholder: nullable ? "all" : "", value: def ? def.join(", ") : "" });
      limits = main.minItems ? `at least ${main.minItems} ids, comma-separated` : "comma-separated";
      read = () => {
        const text = input.value.trim();
        if (!text && nullable) return null;
        const items = text.split(/[\s,]+/).filter(Boolean);
        const bad = items.filter((t) => !/^\d+$/.test(t));
        if (bad.length) throw new SceneProblem(`${name}: ${bad.join(", ")} ${bad.length === 1 ? "is not a view id" : "are not view ids"} (non-negative integers)`);
        const values = items.map(Number);
        if (main.minItems && values.length < main.minItems) throw new SceneProblem(`${name}: give at least ${main.minItems} ids, got ${values.length}`);
        if (new Set(values).size !== values.length) throw new SceneProblem(`${name}: view ids must be unique`);
        return values;
      };
    } else {
      input = el("input", { id, name, type: "text", value: def ?? "" });
      read = () => input.value;
    }
    fields.push({ name, read, def });
    node.append(
      el(
        "div.field",
        {},
        el("label", { for: id, text: raw.title || prop.title || name }),
        input,
        el("small.help", { text: [raw.description || prop.description, limits && `(${limits})`, `default ${def === null ? "all" : JSON.stringify(def)}`].filter(Boolean).join(" ") }),
      ),
    );
  }
  return {
    node,
    read() {
      const params = {};
      const problems = [];
      for (const f of fields) {
        try {
          const v = f.read();
          if (JSON.stringify(v) !== JSON.stringify(f.def)) params[f.name] = v;
        } catch (exc) {
          problems.push(exc.message);
        }
      }
      if (problems.length) throw new SceneProblem(problems.join("\n"));
      return params;
    },
  };
}

export async function renderNewJob(root, navigate) {
  root.replaceChildren(el("p", { text: "Loading the server's options…" }));
  let options;
  try {
    options = await getJson("/options");
  } catch (exc) {
    showProblem(exc);
    root.replaceChildren(el("p.error", { text: `The server's options could not be read: ${exc.message}` }));
    return;
  }
  const form = paramsForm(options);
  let chosen = null; // {label, entries} | {label, archive}
  const summary = el("div#scene-summary.summary", { text: "No scene chosen yet." });
  const checks = el("pre#scene-checks.checks");
  const bar = progressBar(0);
  const progressText = el("div#upload-text.progress-text");
  const progress = el("div#upload-progress.upload", { hidden: true }, bar, progressText);
  const submit = el("button#submit.primary", { type: "button", text: "Check and submit", disabled: true });
  const folderInput = el("input#pick-folder", { type: "file", webkitdirectory: true, multiple: true });
  const archiveInput = el("input#pick-archive", { type: "file", accept: ".zip,.tar,.gz,.tgz,.bz2,.tbz2,.xz,.txz" });
  const limits = options.limits;

  const choose = async (label, getEntries, archive = null) => {
    delete summary.dataset.kind;
    checks.textContent = "";
    checks.className = "checks";
    try {
      let entries = archive ? await archiveEntries(archive) : await getEntries();
      if (archive && entries === null) {
        chosen = { label, archive };
        summary.textContent = `${label}: ${formatBytes(archive.size)}; this compression is unpacked and checked by the server`;
      } else {
        const { files, leftOut } = sceneFiles(entries);
        entries = null;
        chosen = { label, files, leftOut };
        const images = files.filter((f) => f.path.startsWith("images/")).length;
        const bytes = files.reduce((s, f) => s + f.size, 0);
        const photos = isPhotoScene(files);
        summary.dataset.kind = photos ? "photos" : "mvsnet";
        const what = photos ? `${images} photos without cameras (the job runs structure from motion first)` : `${images} views`;
        summary.textContent = `${label}: ${files.length} files, ${what}, ${formatBytes(bytes)}` + (leftOut.length ? `; not sent (not part of a scene): ${leftOut.slice(0, 5).join(", ")}${leftOut.length > 5 ? " …" : ""}` : "");
      }
      submit.disabled = false;
    } catch (exc) {
      chosen = null;
      submit.disabled = true;
      checks.className = "checks bad";
      checks.textContent = exc.message;
    }
  };

  const drop = el(
    "div#drop.drop",
    {
      ondragover: (e) => {
        e.preventDefault();
        drop.classList.add("over");
      },
      ondragleave: () => drop.classList.remove("over"),
      ondrop: (e) => {
        e.preventDefault();
        drop.classList.remove("over");
        const files = [...e.dataTransfer.files];
        if (files.length === 1 && ARCHIVE.test(files[0].name)) choose(files[0].name, null, files[0]);
        else {
          const items = [...e.dataTransfer.items];
          choose(files.map((f) => f.name).join(", "), () => droppedEntries(items));
        }
      },
    },
    el("p", { text: "Drop a scene folder (images/, cams/, pair.txt), a folder of 3 or more photos without cameras (structure from motion runs first), or an archive of one here" }),
    el("div.pickers", {}, el("label", {}, "or pick a folder ", folderInput), el("label", {}, "or an archive ", archiveInput)),
  );
  folderInput.addEventListener("change", () => {
    const files = [...folderInput.files];
    if (!files.length) return;
    choose(files[0].webkitRelativePath.split("/")[0] || "folder", async () => files.map((f) => ({ path: f.webkitRelativePath || f.name, blob: f })));
  });
  archiveInput.addEventListener("change", () => {
    const file = archiveInput.files[0];
    if (file) choose(file.name, null, file);
  });

  submit.addEventListener("click", async () => {
    checks.className = "checks";
    checks.textContent = "";
    let params;
    try {
      params = form.read();
      if (chosen.files) {
        const { views, selected, photos } = await checkScene(chosen.files, limits, params.views || null);
        checks.textContent = photos
          ? `checked here: ${views} photos without cameras; the job runs structure from motion first, then reconstructs the photos it places; the server's limits hold`
          : `checked here: ${views} views, ${selected} to reconstruct; the server's limits hold`;
      }
    } catch (exc) {
      checks.className = "checks bad";
      checks.textContent = exc.message;
      return;
    }
    submit.disabled = true;
    progress.hidden = false;
    const notes = [];
    const say = (text) => {
      notes.push(text);
      checks.textContent += "\n" + text;
    };
    const onProgress = ({ sent, total, file, done, of }) => {
      bar.set(total ? (100 * sent) / total : 100);
      progressText.textContent = `${formatBytes(sent)} of ${formatBytes(total)} · ${done} of ${of} files${file ? " · " + file : ""}`;
    };
    try {
      const job = chosen.files ? await submitFiles(chosen.files, params, { onProgress, say }) : await submitArchive(chosen.archive, params, { onProgress });
      bar.set(100);
      progressText.textContent = `job ${job.id} is ${job.status}`;
      navigate(`#/jobs/${job.id}`);
    } catch (exc) {
      showProblem(exc);
      checks.className = "checks bad";
      checks.textContent += (checks.textContent ? "\n" : "") + exc.message + (exc.status ? "" : "\nSubmit again to resume the upload.");
      submit.disabled = false;
    }
  });

  root.replaceChildren(
    el(
      "section.new",
      {},
      el("h1", { text: "New job" }),
      el("p.limits", { text: `Server limits: ${limits.max_views} views, ${limits.max_files} files, ${formatBytes(limits.max_file_bytes)} per file, ${formatBytes(limits.max_upload_bytes)} in all · queue ${options.queue}` }),
      drop,
      summary,
      form.node,
      el("div.actions", {}, submit),
      checks,
      progress,
    ),
  );
}
