/*
 * memcheck_canary.c -- a program with one deliberate memory or UB error per mode,
 * so the tests can show that the checker options they use (valgrind memcheck,
 * ASan + UBSan) do report what they are meant to: a clean run of the plant host
 * under the same options then means something.
 *
 * Usage: memcheck_canary leak|overflow|ub|none
 */
#include <limits.h>
#include <stdio.h>
#include <stdlib.h>
#include <string.h>

int main(int argc, char **argv)
{
    const char *mode = argc > 1 ? argv[1] : "none";
    if (strcmp(mode, "leak") == 0) {
        char *p = malloc(64);
        if (p) p[0] = 1;
        p = NULL; /* the only pointer is dropped: 64 bytes definitely lost */
        printf("leaked\n");
    } else if (strcmp(mode, "overflow") == 0) {
        volatile int n = 8;
        int *p = malloc(sizeof *p * (size_t)n);
        p[n] = 1; /* one past the end */
        printf("%d\n", p[n]);
        free(p);
    } else if (strcmp(mode, "ub") == 0) {
        volatile int big = INT_MAX;
        int r = big + 1; /* signed overflow */
        printf("%d\n", r);
    }
    return 0;
}
