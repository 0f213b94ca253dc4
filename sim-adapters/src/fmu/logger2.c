/* FMI 2's logger callback is variadic: `message` is a printf format and its arguments follow.
 * Rust cannot define a variadic function, so this one, compiled with the crate (build.rs), formats
 * the message with vsnprintf and hands the text to the Rust sink. Longer messages are cut at
 * 4 KiB. (FMI 2's `#<type><value reference>#` references stay as written.) */
#include <stdarg.h>
#include <stdio.h>

void ddabs_fmi2_log_formatted(void *env, int status, const char *category, const char *message);

void ddabs_fmi2_logger(void *env, const char *instance, int status, const char *category,
                       const char *message, ...) {
    char text[4096];
    va_list args;
    (void)instance;
    if (message == NULL) {
        ddabs_fmi2_log_formatted(env, status, category, NULL);
        return;
    }
    va_start(args, message);
    vsnprintf(text, sizeof text, message, args);
    va_end(args);
    ddabs_fmi2_log_formatted(env, status, category, text);
}
