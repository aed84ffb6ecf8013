//! The `completions SHELL` and `man` subcommands both binaries have: what
//! packagers install under /usr/share/bash-completion, zsh's
//! site-functions and /usr/share/man.

use std::io::Write;

use anyhow::Context;
use clap::CommandFactory;

/// The completion script for `shell` on stdout.
pub fn completions<C: CommandFactory>(shell: clap_complete::Shell) -> anyhow::Result<()> {
    let mut cmd = C::command();
    let name = cmd.get_name().to_string();
    clap_complete::generate(shell, &mut cmd, name, &mut std::io::stdout());
    Ok(())
}

/// The man page (roff) on stdout: the program, then each subcommand's own section.
pub fn man<C: CommandFactory>() -> anyhow::Result<()> {
    let cmd = C::command();
    let mut out = Vec::new();
    clap_mangen::Man::new(cmd.clone()).render(&mut out).context("man page")?;
    for sub in cmd.get_subcommands().filter(|s| !s.is_hide_set()) {
        let sub = sub.clone().name(format!("{}-{}", cmd.get_name(), sub.get_name()));
        clap_mangen::Man::new(sub).render(&mut out).context("man page")?;
    }
    std::io::stdout().lock().write_all(&out).context("writing to stdout")
}
