//! What the three binaries share: logging set-up and stdout that ends
//! quietly on a closed pipe. Included by each with `#[path]` (a directory
//! without `main.rs`, so Cargo does not take it for a binary).
#![allow(dead_code)] // each binary uses a part

use std::io::{self, IsTerminal, Write};

/// Colour in logs only on a terminal, and never with `NO_COLOR` set to
/// anything non-empty (<https://no-color.org>).
pub fn use_colour(stderr_is_tty: bool, no_color: Option<std::ffi::OsString>) -> bool {
    stderr_is_tty && no_color.is_none_or(|v| v.is_empty())
}

/// `tracing` to stderr with the EnvFilter `filter`.
pub fn init_logging(filter: &str) {
    let ansi = use_colour(io::stderr().is_terminal(), std::env::var_os("NO_COLOR"));
    tracing_subscriber::fmt()
        .with_env_filter(tracing_subscriber::EnvFilter::new(filter))
        .with_writer(io::stderr)
        .with_ansi(ansi)
        .init();
}

/// Value parser of flags that must be a positive number (negative values
/// reach it: `allow_negative_numbers`, and are refused with this message).
pub fn positive(s: &str) -> Result<f64, String> {
    match s.parse::<f64>() {
        Ok(v) if v.is_finite() && v > 0.0 => Ok(v),
        _ => Err(format!("`{s}` is not a positive number")),
    }
}

/// Exit status after stdout was closed by the reader (`| head`): 128 + SIGPIPE,
/// what a Unix tool killed by SIGPIPE reports.
pub const EXIT_PIPE: i32 = 141;

/// Stdout failed: a closed pipe ends the process quietly (like `cat | head`);
/// another error is reported.
pub fn stdout_failed(e: &io::Error) -> ! {
    if e.kind() != io::ErrorKind::BrokenPipe {
        let _ = writeln!(io::stderr(), "cannot write to stdout: {e}");
        std::process::exit(1);
    }
    std::process::exit(EXIT_PIPE)
}

/// Writes to stdout, or ends quietly on a closed pipe ([`stdout_failed`]).
pub fn out(args: std::fmt::Arguments<'_>) {
    let mut o = io::stdout().lock();
    if let Err(e) = o.write_fmt(args).and_then(|_| o.flush()) {
        stdout_failed(&e);
    }
}

/// `println!` that ends quietly on a closed pipe instead of panicking.
#[allow(unused_macros)]
macro_rules! outln {
    () => { $crate::common::out(format_args!("\n")) };
    ($($t:tt)*) => { $crate::common::out(format_args!("{}\n", format_args!($($t)*))) };
}

/// `print!` that ends quietly on a closed pipe instead of panicking.
#[allow(unused_macros)]
macro_rules! out {
    ($($t:tt)*) => { $crate::common::out(format_args!($($t)*)) };
}
