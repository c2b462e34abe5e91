/*
 * host_common.h -- what the plain-C test masters (plant_host.c, cycles_host.c,
 * plant_errors_host.c) share: opening a shared library on Linux and Windows,
 * a logger that prints the FMU's messages verbatim, and the LOAD / CHECK macros.
 */
#ifndef FDF_TEST_HOST_COMMON_H
#define FDF_TEST_HOST_COMMON_H

#include <stdio.h>

#include "fmi2Functions.h"

#ifdef _WIN32
#include <windows.h>
typedef HMODULE lib_handle;
static lib_handle lib_open(const char *path) { return LoadLibraryA(path); }
static void *lib_symbol(lib_handle lib, const char *name)
{
    return (void *)(size_t)GetProcAddress(lib, name); /* via size_t: no cast warning */
}
static void lib_close(lib_handle lib) { FreeLibrary(lib); }
static const char *lib_error(void)
{
    static char text[64];
    snprintf(text, sizeof text, "LoadLibrary error %lu", (unsigned long)GetLastError());
    return text;
}
#else
#include <dlfcn.h>
typedef void *lib_handle;
static lib_handle lib_open(const char *path) { return dlopen(path, RTLD_NOW | RTLD_LOCAL); }
static void *lib_symbol(lib_handle lib, const char *name) { return dlsym(lib, name); }
static void lib_close(lib_handle lib) { dlclose(lib); }
static const char *lib_error(void) { return dlerror(); }
#endif

static void host_logger(fmi2ComponentEnvironment env, fmi2String instance, fmi2Status status,
                        fmi2String category, fmi2String message, ...)
{
    (void)env;
    /* The plant formats its messages itself; print them verbatim. */
    fprintf(stderr, "[%s] %s (status %d): %s\n", category, instance, (int)status, message);
}

/* Look an FMI function up in `lib`; main returns 1 when it is missing. */
#define LOAD(type, name)                                                        \
    type name = (type)lib_symbol(lib, #name);                                   \
    if (name == NULL) { fprintf(stderr, "missing symbol %s\n", #name); return 1; }

/* Call an FMI function; main returns 1 on a status worse than fmi2Warning. */
#define CHECK(call)                                                             \
    do {                                                                        \
        fmi2Status s_ = (call);                                                 \
        if (s_ > fmi2Warning) { fprintf(stderr, "%s failed (%d)\n", #call, (int)s_); return 1; } \
    } while (0)

#endif
