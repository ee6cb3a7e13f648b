/* median.h: the median of timing samples, for the CLI's --repeat. */
#ifndef PYD_MEDIAN_H
#define PYD_MEDIAN_H

#include <stddef.h>
#include <stdlib.h>

static inline int pyd_compare_doubles(const void *a, const void *b) {
    const double x = *(const double *)a, y = *(const double *)b;
    return (x > y) - (x < y);
}

/* The median of n >= 1 values (the mean of the middle two for even n). Sorts them in place, so
 * values[0] is the minimum afterwards. */
static inline double pyd_median(double *values, size_t n) {
    qsort(values, n, sizeof *values, pyd_compare_doubles);
    return n % 2 ? values[n / 2] : 0.5 * (values[n / 2 - 1] + values[n / 2]);
}

#endif /* PYD_MEDIAN_H */
