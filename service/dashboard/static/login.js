// The sign-in form: POST the token as JSON, then go where the page asked.
import { postJson } from "./common.js";

const form = document.getElementById("login-form");
const message = document.getElementById("login-message");

form.addEventListener("submit", async (event) => {
  event.preventDefault();
  const data = new FormData(form);
  const token = String(data.get("token") || "").trim();
  message.className = "message";
  if (!token) {
    message.textContent = "Paste your API token first.";
    message.classList.add("error");
    return;
  }
  const button = form.querySelector("button[type=submit]");
  button.disabled = true;
  message.textContent = "Signing in…";
  try {
    const answer = await postJson("/dashboard/login", {
      token,
      read_only: data.get("read_only") === "on",
      next: form.dataset.next || "",
    });
    message.textContent = "Signed in.";
    window.location.assign(answer.next || "/dashboard/");
  } catch (error) {
    message.textContent = error.message;
    message.classList.add("error");
    button.disabled = false;
  }
});
