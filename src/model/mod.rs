//! The multi-task model: a shared feature extractor feeding a caption head and an
//! interaction-graph head (SPEC §0–§5).

pub mod caption;
pub mod cbs;
pub mod config;
pub mod device;
pub mod error;
pub mod extractor;
pub mod graph;
pub mod init;
pub mod kernels;
pub mod mtl;
pub mod seeded_init;
pub mod validate;

/// The inference path an environment variable `var` picks (`SURGSCENE_CONV`,
/// `SURGSCENE_CAPTION`): unset or empty → `default`, else the value of the matching name in
/// `choices` (case and surrounding blanks ignored). Any other value is an error naming the
/// choices, so a typo does not silently measure the wrong path.
pub(crate) fn env_choice<T: Copy>(var: &str, default: T, choices: &[(&str, T)]) -> candle_core::Result<T> {
    let Ok(v) = std::env::var(var) else { return Ok(default) };
    let v = v.trim().to_ascii_lowercase();
    if v.is_empty() {
        return Ok(default);
    }
    match choices.iter().find(|(name, _)| *name == v) {
        Some(&(_, t)) => Ok(t),
        None => {
            let names: Vec<String> = choices.iter().map(|(n, _)| format!("{n:?}")).collect();
            candle_core::bail!("{var}={v:?}: expected {}", names.join(", "))
        }
    }
}

#[cfg(test)]
mod tests {
    use super::env_choice;

    /// Unset or blank → the default; a listed name in any case → its value; anything else an
    /// error that names the variable and the choices. (A variable only this test uses, so
    /// setting it cannot race another test.)
    #[test]
    fn env_choice_reads_the_listed_names_and_refuses_others() {
        const VAR: &str = "SURGSCENE_TEST_ENV_CHOICE";
        let choices = [("fast", 1), ("direct", 2), ("candle", 3)];
        std::env::remove_var(VAR);
        assert_eq!(env_choice(VAR, 1, &choices).unwrap(), 1);
        for (value, want) in [(" ", 1), ("direct", 2), (" Candle ", 3), ("FAST", 1)] {
            std::env::set_var(VAR, value);
            assert_eq!(env_choice(VAR, 1, &choices).unwrap(), want, "{value:?}");
        }
        std::env::set_var(VAR, "drect");
        let e = env_choice(VAR, 1, &choices).unwrap_err().to_string();
        assert!(e.contains(VAR) && e.contains("\"drect\"") && e.contains("\"direct\""), "{e}");
        std::env::remove_var(VAR);
    }
}
